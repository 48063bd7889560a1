"""The participant's page and the overlays both views share.

The participant's page (``/participant`` on the console's one port) is the scene alone, seen
from the participant's eye point, for a second monitor, a projector or a headset's browser: no
panel, no e-stop button, no gizmo, no notices. It is a second viser server on its own private
Unix socket (:func:`app.console.relay.start_private_viser`), relayed one way only
(:class:`app.console.relay.ViserRelay` with ``read_only=True``: nothing the page sends reaches
any server), and the viewer thread draws the same :class:`app.console.scene.Scene` into it.

The eye point is the layout's (:attr:`app.experiment.layout.Layout.eye_position_world`): the
operator's head, 0.35 m behind the hand start (away from the robot) and 0.45 m above it,
looking at the effector start, as the paper's headset saw the arm. The page's camera is not
draggable (the canvas takes no pointer input), so a touch on the projector's PC cannot move it.

Overlays (viser GUI HTML, which the client renders as it is, without script): a latched red
E-STOPPED banner over the scene while the e-stop is engaged (both views), the "view stale"
heartbeat (the participant's; the console has its own), and in the console a small top and
side view of the workspace (:func:`depth_map_svg`) so the experimenter judges depth at a glance.
"""

from __future__ import annotations

import html
import time
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
import viser

from app.console.scene import (
    DESIRED_RGB,
    DESIRED_SIZE_M,
    EFFECTOR_RGB,
    EFFECTOR_SIZE_M,
    HAND_RGB,
    TARGET_OK_RGB,
    TARGET_RGB,
    TARGET_SIZE_M,
    Scene,
)

if TYPE_CHECKING:
    from app.console.runtime import ViewState
    from app.experiment.layout import Layout
    from robot.model import RobotModel

#: Where the participant's page is served on the console's port.
PARTICIPANT_PATH = "/participant"
#: The participant's camera's vertical field of view (degrees): a monitor or projector at
#: arm's length; a headset's browser shows the same picture.
PARTICIPANT_FOV_DEG = 60.0
#: How often the console's top/side view is redrawn (Hz): it is HTML, rebuilt by the browser.
DEPTH_MAP_RATE_HZ = 5.0

#: Added to the participant's page: the panel and the notices hidden, our overlays kept (a
#: child may be visible in a hidden parent), and the canvas not draggable.
PARTICIPANT_CSS = (
    "<style>"
    # Nothing of viser's page but the scene's canvas and our overlays (the banner): not its
    # floating panel or dock, nor a phone's bottom sheet ("Connected" and the settings with
    # Reset View, which carries no attribute to pick it by), nor what a later viser adds.
    # The "view stale" overlay is left out of the rule: its own animation shows it (an
    # !important visibility overrides an animation; hidden here, the participant's scene froze
    # with no word when serve stopped, while the console said "view stale"). In :where(), of
    # no specificity: a :not() of a class outweighed the canvas's rule below and hid the scene.
    "body *:where(:not(.wand-view-stale,.wand-view-stale *)){visibility:hidden!important}"
    "canvas,.wand-overlay,.wand-overlay *{visibility:visible!important}"
    ".mantine-Notifications-root{display:none!important}"
    "canvas{pointer-events:none!important}"
    "</style>"
)
#: Added to the participant's page first: whether its WebGL is software (SwiftShader, llvmpipe:
#: a PC without a GPU, a VM), as ``self.wandSoftwareWebGL``, read from a probe context's
#: renderer name (which :data:`app.console.relay.HIDE_RENDERER_NOTICE` records as
#: ``self.wandRenderer``). Only there does the page give up picture quality for frames (no
#: multisampling, a lower pixel ratio, below): a GPU draws this scene at full quality far faster
#: than the viewer's rate. ``?webgl=software`` or ``?webgl=gpu`` in the URL decides instead.
PARTICIPANT_SOFTWARE_WEBGL_JS = (
    "<script>(() => {"
    "const forced = new URL(location.href).searchParams.get('webgl');"
    "let software = forced === 'software';"
    "if (forced !== 'software' && forced !== 'gpu') {"
    " try {"
    "  const gl = document.createElement('canvas').getContext('webgl');"
    "  if (gl) {"
    "   gl.getExtension('WEBGL_debug_renderer_info');"
    "   software = /swiftshader|llvmpipe|softpipe|software|basic render/i"
    "    .test(self.wandRenderer || '');"
    "   const lose = gl.getExtension('WEBGL_lose_context'); if (lose) lose.loseContext(); }"
    " } catch (e) { software = false; } }"
    "self.wandSoftwareWebGL = software;"
    "})();</script>"
)
#: Added to the participant's page before viser's bundle, in software WebGL only: its WebGL
#: context without multisampling. viser's canvas asks for antialiasing (4x MSAA), which in
#: software WebGL (SwiftShader) about doubled the cost of each frame of this scene (its table,
#: lines and translucent layers are each rasterised per sample, then resolved): 37 -> 19 ms a
#: frame at 1280x800 measured in the page, against the bare box's 11 -> 7.5 ms. The world-unit
#: lines (every edge, ring and grid line) keep their own smoothed edges (viser draws them a
#: second time with a soft fringe); only the meshes' silhouettes lose their smoothing.
PARTICIPANT_NO_MSAA_JS = (
    "<script>(() => {"
    "if (!self.wandSoftwareWebGL) return;"
    "const kinds = new Set(['webgl', 'webgl2', 'experimental-webgl']);"
    "const get = HTMLCanvasElement.prototype.getContext;"
    "HTMLCanvasElement.prototype.getContext = function (kind, attributes) {"
    " if (kinds.has(kind)) attributes = {...(attributes || {}), antialias: false};"
    " return get.call(this, kind, attributes); };"
    "})();</script>"
)
#: The participant page's pixel ratio in software WebGL, as a fraction of the screen's (capped
#: at 2, as viser's canvas caps it; with a GPU the page keeps viser's own): the canvas is drawn
#: at 0.75 of the window's pixels in each direction and scaled up by the browser. viser lowers
#: its pixel ratio to the same floor by itself when a page draws under 38 frames/s for 2.5 s (its
#: adaptive resolution), which a software-WebGL page always does with this scene, but only
#: after starting at full resolution, and it resizes the canvas (new buffers, slow frames) at
#: each step. Fixed from the start, a frame costs the scene's rasterisation and the
#: compositor's read-back of the canvas at 56 % of the pixels (in the page, at 1280x800 without
#: multisampling: 22 -> 15 ms a frame). A page opened with its own ``?fixedDpr=`` (viser's
#: setting, e.g. ``?fixedDpr=1``) keeps it.
PARTICIPANT_PIXEL_RATIO = 0.75
#: The most canvas pixels the participant page draws a frame in software WebGL: in a larger
#: window its pixel ratio goes down from :data:`PARTICIPANT_PIXEL_RATIO` to fit, to
#: :data:`PARTICIPANT_MIN_PIXEL_RATIO` at least. A frame's cost in software WebGL is about its
#: pixels (rasterised by the CPU, then read back by the compositor). At 0.75 of a 1280x800
#: window (576 000 pixels) a frame cost about as long as the viewer's period, so while the arm
#: moved the page was always drawing: a new pose waited behind the frame in progress. A/B at
#: 1280x800, alternately in one hour (``benchmarks/view.py``, 40 jumps each), pose to pixels
#: over the bare viser page's, p50/p95: 1.57/1.79x and 1.18/1.19x at 0.75, 1.02/1.01x and
#: 1.16/1.12x at this budget. It gives 0.56 there and 0.59 at 1280x720; windows up to 755x475
#: keep 0.75.
PARTICIPANT_PIXEL_BUDGET = 320_000
#: The lowest pixel ratio the budget may set (a 1920x1080 window gets it; 0.39 would fit).
PARTICIPANT_MIN_PIXEL_RATIO = 0.4
#: In software WebGL, sets viser's ``fixedDpr`` page setting (read from the URL when its bundle
#: starts) to :data:`PARTICIPANT_PIXEL_RATIO` times the screen's pixel ratio, or less in a
#: window too large for :data:`PARTICIPANT_PIXEL_BUDGET`, unless the URL gives one. The window's
#: size is read once, when the page opens: open it at the size it is shown at (full screen).
PARTICIPANT_PIXEL_RATIO_JS = (
    "<script>(() => {"
    "const url = new URL(location.href);"
    "if (!self.wandSoftwareWebGL || url.searchParams.has('fixedDpr')) return;"
    "const screen = Math.min(Math.max(self.devicePixelRatio || 1, 1), 2);"
    f"const most = {PARTICIPANT_PIXEL_RATIO} * screen;"
    "const area = (self.innerWidth || 0) * (self.innerHeight || 0);"
    f"const fits = area > 0 ? Math.sqrt({PARTICIPANT_PIXEL_BUDGET} / area) : most;"
    f"const ratio = Math.max(Math.min(most, fits), Math.min(most, {PARTICIPANT_MIN_PIXEL_RATIO}));"
    "url.searchParams.set('fixedDpr', String(Math.round(ratio * 100) / 100));"
    "history.replaceState(history.state, '', url);"
    "})();</script>"
)
#: Added to the participant's page before viser's bundle: viser's background-image quad culled
#: while it shows no image. viser draws a full-screen quad in every frame for its background
#: image; with no image its fragment shader discards every pixel, but only after running for
#: each of them (and it writes the depth itself, so no pixel is rejected early). In software
#: WebGL that was a quarter of this scene's frame (in the page at 1280x800, no multisampling:
#: 22.7 -> 15.4 ms a frame). The quad's program is recognised at link time by its fragment
#: shader (viser's ``depthMap`` / ``hasDepth`` uniforms and its ``if (!enabled)`` early exit);
#: its vertex shader is given the same ``enabled`` uniform and moves the quad out of view while
#: it is false, so nothing is rasterised. With an image (``enabled`` true) it is drawn as before;
#: a viser whose shader reads otherwise is left as it is.
PARTICIPANT_NO_BACKGROUND_QUAD_JS = (
    "<script>(() => {"
    "const marks = ['uniform sampler2D depthMap;', 'uniform bool hasDepth;', 'if (!enabled)'];"
    "const line = 'gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0);';"
    "const tag = '// wand: culled without an image';"
    "for (const C of [self.WebGLRenderingContext, self.WebGL2RenderingContext]) {"
    " if (!C) continue; const link = C.prototype.linkProgram;"
    " C.prototype.linkProgram = function (program) {"
    "  const shaders = this.getAttachedShaders(program) || [];"
    "  const of = (type) =>"
    "   shaders.find((s) => this.getShaderParameter(s, this.SHADER_TYPE) === type);"
    "  const fs = of(this.FRAGMENT_SHADER), vs = of(this.VERTEX_SHADER);"
    "  const fsrc = fs ? this.getShaderSource(fs) || '' : '';"
    "  const vsrc = vs ? this.getShaderSource(vs) || '' : '';"
    "  if (marks.every((m) => fsrc.includes(m)) && vsrc.includes(line) && !vsrc.includes(tag)) {"
    "   const at = vsrc.lastIndexOf('void main()');"
    "   this.shaderSource(vs, vsrc.slice(0, at) + 'uniform bool enabled; ' + tag + '\\n'"
    "    + vsrc.slice(at).replace(line,"
    "     line + ' if (!enabled) gl_Position = vec4(2.0, 2.0, 2.0, 1.0);'));"
    "   this.compileShader(vs); }"
    "  return link.call(this, program); }; }"
    "})();</script>"
)
#: The participant page's scripts, in the order they run (the renderer probe first: the others
#: read what it decided).
PARTICIPANT_SCRIPTS = (
    PARTICIPANT_SOFTWARE_WEBGL_JS,
    PARTICIPANT_NO_MSAA_JS,
    PARTICIPANT_PIXEL_RATIO_JS,
    PARTICIPANT_NO_BACKGROUND_QUAD_JS,
)
#: Everything added to the participant's page's head.
PARTICIPANT_HEAD = PARTICIPANT_CSS + "".join(PARTICIPANT_SCRIPTS)


def estop_banner_html(
    estopped: bool, fault: str | None, participant: bool, input_lost: bool = False
) -> str:
    """The banner over a view while the arm is stopped (empty when it is not).

    E-stop: "E-STOPPED" in red, latched until re-armed (the controller latches it). A fault
    stops the arm too: the participant sees "STOPPED"; the console has its own fault banner
    with the reason, in the panel. ``input_lost`` (the running trial's hand is lost): the
    participant sees, in amber, why the arm waits (the console says it in its panel).
    """
    background = "#c0141c"
    if estopped:
        words = "E-STOPPED" if participant else "E-STOPPED: the arm is stopped until re-armed"
    elif fault is not None and participant:
        words = "STOPPED"
    elif input_lost and participant:
        words = "TRACKING LOST: the arm waits until your hand is seen again"
        background = "#b35c00"
    else:
        return ""
    if participant:
        size = 44 if background == "#c0141c" else 30
        place = f"left:0;right:0;top:0;text-align:center;font-size:{size}px;padding:18px"
    else:
        place = "left:16px;top:16px;font-size:24px;padding:10px 18px;border-radius:6px"
    return (
        f'<div class="wand-overlay" id="wand-estop" style="position:fixed;{place};'
        f"z-index:9000;background:{background};color:#fff;font-family:sans-serif;"
        'font-weight:700;pointer-events:none;box-shadow:0 2px 10px rgba(0,0,0,.4)">'
        f"{html.escape(words)}</div>"
    )


def _square(x: float, y: float, size: float, rgb: tuple[int, int, int], fill: bool) -> str:
    colour = f"rgb{rgb}"
    style = f'fill="{colour}" fill-opacity="0.85"' if fill else 'fill="none"'
    return (
        f'<rect x="{x - size / 2:.1f}" y="{y - size / 2:.1f}" width="{size:.1f}" '
        f'height="{size:.1f}" {style} stroke="{colour}" stroke-width="2"/>'
    )


def depth_map_svg(view: ViewState, layout: Layout) -> str:
    """A top view and a side view of the workspace with the cubes, as SVG (in the console).

    Top view: the participant's left-right (world y) across, depth (world x) up the page, the
    robot at the top. Side view: depth (world x) across, the robot on the left, height (z) up,
    the table as a line. Cubes are drawn to scale: target red (green in tolerance), current
    magenta, desired dark blue (only while feedback is shown), the hand a tan dot.
    """
    box = layout.box
    lo, hi = np.array(box.lower_m), np.array(box.upper_m)
    base = layout.T_world_base.translation
    hand_start = layout.T_world_hand_start.translation
    x0, x1 = min(lo[0], base[0]) - 0.1, max(hi[0], hand_start[0]) + 0.1
    y0, y1 = lo[1] - 0.1, hi[1] + 0.1
    z0, z1 = box.table_z_m - 0.05, hi[2] + 0.1
    width_px = 150.0
    s = width_px / max(y1 - y0, x1 - x0)  # px per metre, the same in both views

    def top(p: np.ndarray) -> tuple[float, float]:
        return (p[1] - y0) * s, (x1 - p[0]) * s

    def side(p: np.ndarray) -> tuple[float, float]:
        return (p[0] - x0) * s, (z1 - p[2]) * s

    cubes: list[tuple[pin.SE3 | None, float, tuple[int, int, int], bool]] = [
        (
            view.T_world_target,
            TARGET_SIZE_M,
            TARGET_OK_RGB if view.in_tolerance else TARGET_RGB,
            False,
        ),
        (view.T_world_effector, EFFECTOR_SIZE_M, EFFECTOR_RGB, False),
        (view.T_world_desired if view.feedback else None, DESIRED_SIZE_M, DESIRED_RGB, True),
    ]

    def panel(project: object, rect: tuple[np.ndarray, np.ndarray], extra: str) -> str:
        assert callable(project)
        (ax, ay), (bx, by) = project(rect[0]), project(rect[1])
        parts = [
            f'<rect x="{min(ax, bx):.1f}" y="{min(ay, by):.1f}" width="{abs(bx - ax):.1f}" '
            f'height="{abs(by - ay):.1f}" fill="none" stroke="rgb(90,160,230)" '
            'stroke-width="1.5"/>',
            extra,
        ]
        for T, size, rgb, fill in cubes:
            if T is not None:
                cx, cy = project(T.translation)
                parts.append(_square(cx, cy, size * s, rgb, fill))
        if view.T_world_hand is not None:
            hx, hy = project(view.T_world_hand.translation)
            parts.append(f'<circle cx="{hx:.1f}" cy="{hy:.1f}" r="4" fill="rgb{HAND_RGB}"/>')
        return "".join(parts)

    floor = max(lo[2], box.floor_z_m)
    bx, by = top(base)
    top_svg = panel(
        top,
        (np.array([lo[0], lo[1], 0.0]), np.array([hi[0], hi[1], 0.0])),
        f'<circle cx="{bx:.1f}" cy="{by:.1f}" r="6" fill="rgb(110,110,115)"/>',
    )
    tz = (z1 - box.table_z_m) * s
    sx, sy = side(base)
    side_svg = panel(
        side,
        (np.array([lo[0], 0.0, floor]), np.array([hi[0], 0.0, hi[2]])),
        f'<line x1="0" y1="{tz:.1f}" x2="{(x1 - x0) * s:.1f}" y2="{tz:.1f}" '
        'stroke="rgb(150,120,90)" stroke-width="4"/>'
        f'<rect x="{sx - 6:.1f}" y="{sy:.1f}" width="12" height="{tz - sy:.1f}" '
        'fill="rgb(110,110,115)"/>',
    )
    w_top, h_top = (y1 - y0) * s, (x1 - x0) * s
    w_side, h_side = (x1 - x0) * s, (z1 - z0) * s
    label = 'font-size="11" fill="#333" font-family="sans-serif"'
    return (
        '<div class="wand-overlay" id="wand-depth-map" style="position:fixed;left:12px;'
        "bottom:96px;z-index:8000;background:rgba(255,255,255,.88);border-radius:6px;"
        'padding:6px;pointer-events:none;box-shadow:0 1px 6px rgba(0,0,0,.25)">'
        f'<svg width="{w_top + w_side + 16:.0f}" height="{max(h_top, h_side) + 16:.0f}">'
        f'<text x="2" y="11" {label}>top (robot up)</text>'
        f'<g transform="translate(0,14)">{top_svg}</g>'
        f'<text x="{w_top + 16:.0f}" y="11" {label}>side (robot left)</text>'
        f'<g transform="translate({w_top + 16:.0f},14)">{side_svg}</g>'
        "</svg></div>"
    )


class ParticipantView:
    """The participant's viser server: the scene and its overlays, nothing that takes input.

    Args:
        server: a viser server of its own (on its private socket).
        robot, layout: as for :class:`app.console.scene.Scene`.
    """

    def __init__(self, server: viser.ViserServer, robot: RobotModel, layout: Layout) -> None:
        from app.console.viewer import stale_overlay_html

        self.server = server
        server.gui.configure_theme(show_logo=False, show_share_button=False)
        self.scene = Scene(server, robot, layout, participant=True)
        server.initial_camera.fov = float(np.radians(PARTICIPANT_FOV_DEG))
        self._stale = stale_overlay_html
        self.stale_overlay = server.gui.add_html(stale_overlay_html(0), order=-1000.0)
        self.estop_banner = server.gui.add_html("", order=-999.0)
        self._beat = 0

    def watched(self) -> bool:
        return bool(self.server.get_clients())

    def draw(self, view: ViewState, link_poses: list[pin.SE3]) -> None:
        with self.server.atomic():
            self.scene.draw(view, link_poses)
            banner = estop_banner_html(
                view.estopped,
                view.fault,
                participant=True,
                input_lost=view.trial_running and view.input_lost,
            )
            if self.estop_banner.content != banner:
                self.estop_banner.content = banner

    def move_desired(self, T_world_desired: pin.SE3) -> None:
        """The desired cube to its new pose now (the viewer's fast lane), in one message
        batch."""
        with self.server.atomic():
            self.scene.move_desired(T_world_desired)

    def heartbeat(self) -> None:
        self._beat += 1
        self.stale_overlay.content = self._stale(self._beat)


class ConsoleOverlays:
    """What the console's view shows over its scene: the E-STOPPED banner, the top/side view,
    and the link to the participant's page (in the panel)."""

    def __init__(
        self, server: viser.ViserServer, layout: Layout, participant_url: str | None
    ) -> None:
        gui = server.gui
        self.layout = layout
        self.estop_banner = gui.add_html("", order=-999.0)
        self.depth_map = gui.add_html("", order=-998.0)
        self._last_map = -float("inf")
        self.participant_link = None
        if participant_url:
            self.participant_link = gui.add_html(
                f'<a href="{html.escape(participant_url)}" target="_blank" rel="noopener">'
                # One line in the panel (two pushed the error plot off a 1280x800 screen).
                "Participant view (new tab) ↗</a>",
                order=-997.0,
            )

    def draw(self, view: ViewState) -> None:
        banner = estop_banner_html(view.estopped, view.fault, participant=False)
        if self.estop_banner.content != banner:
            self.estop_banner.content = banner
        now = time.monotonic()
        if now - self._last_map >= 1.0 / DEPTH_MAP_RATE_HZ:
            self._last_map = now
            svg = depth_map_svg(view, self.layout)
            if self.depth_map.content != svg:
                self.depth_map.content = svg
