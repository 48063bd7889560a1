"""The experiment, the servers and the analysis of wand-teleop.

Importing ``robot`` first lets ``robot.native`` choose, before any compiled module of either
package is loaded, between the compiled build and the source.
"""

import robot  # noqa: F401
