"""Compiles the control tick's modules with mypyc, and the servo's C kernel (the lists are
``robot/native.py``'s COMPILED and C_KERNELS).

Everything else about the package is in pyproject.toml. ``WAND_TELEOP_PURE_PYTHON=1`` at install
time skips the compilation (the package then runs its sources, slower, with the same results).
"""

import os
import runpy

from setuptools import Extension, setup

native = runpy.run_path(os.path.join("robot", "native.py"))

if os.environ.get(native["PURE_ENV"], "") not in ("", "0"):
    ext_modules = []
else:
    from mypyc.build import mypycify

    paths = [os.path.join(*m.split(".")) + ".py" for m in native["COMPILED"]]
    ext_modules = mypycify(paths, group_name=native["GROUP"], opt_level="3")
    for module in native["C_KERNELS"]:
        source = os.path.join(*module.split(".")) + ".c"
        ext_modules.append(Extension(module, [source], extra_compile_args=["-O3"]))

setup(ext_modules=ext_modules)
