"""What each element of the participant's scene costs the page its frames (issue 13).

The participant's scene (:class:`app.console.participant_view.ParticipantView`, the same class
``serve`` draws) on a viser server of its own, moved at the viewer's rate (45 Hz) as during a
stream (the desired and current cubes sliding, the arm turning a little, the heartbeat at
10 Hz), is loaded in Debian's Chromium (software WebGL) once per variant, with the participant
page's own head (its CSS, no multisampling, its pixel ratio, viser's background quad culled):
the scene as it is, then with one element removed or changed (``msaa``, ``dpr_1``,
``background_quad``: the page's settings undone). Frames drawn per
second are counted (three.js's ``renderer.render`` calls, the same hook as
``benchmarks/view.py``) over ``--seconds``, against a bare viser page (one box moved at 45 Hz)
in the same run, loaded first and last (the machine is shared: the two bare figures say how
steady it was). Run from the worktree::

    PYTHONPATH=. .venv/bin/python benchmarks/participant_frames.py [--only full,no_links]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import viser

# Sibling benchmarks: this directory is first on sys.path when a benchmark runs as a script.
from ingest import free_port
from view import CHROMIUM, PARTICIPANT_PAGE_CSS, VIEWER_HZ, chromium, render_hook

from app.console.participant_view import (
    PARTICIPANT_FOV_DEG,
    PARTICIPANT_NO_BACKGROUND_QUAD_JS,
    PARTICIPANT_NO_MSAA_JS,
    PARTICIPANT_SCRIPTS,
    ParticipantView,
)
from app.console.relay import HIDE_RENDERER_NOTICE
from app.console.runtime import Runtime, RuntimeConfig, ViewState
from app.console.scene import DESIRED_RGB, DESIRED_SIZE_M

#: Counts renders of a scene by a WebGL renderer (epoch ms of each).
COUNT_HOOK = render_hook(
    "window.__wandRenders = [];", "window.__wandRenders.push(performance.now());"
)

#: Changes a built view; returns the nodes to keep hidden (the scene shows some every frame).
Variant = Callable[[ParticipantView], list[Any] | None]


def _hide(*names: str) -> Variant:
    def apply(pv: ParticipantView) -> list[Any]:
        hidden: list[Any] = []
        for name in names:
            handles = getattr(pv.scene, name)
            if isinstance(handles, dict):
                hidden.extend(handles.values())
            elif isinstance(handles, list):
                hidden.extend(handles)
            else:
                hidden.append(handles)
        for h in hidden:
            h.visible = False
        return hidden

    return apply


def _opaque_links(pv: ParticipantView) -> None:
    for h in pv.scene.link_handles:
        h.opacity = None


def _no_lights(pv: ParticipantView) -> None:
    pv.server.scene.configure_default_lights(enabled=False, cast_shadow=False)


def _no_env(pv: ParticipantView) -> None:
    pv.server.scene.configure_environment_map(None)


def _no_lights_no_env(pv: ParticipantView) -> None:
    _no_lights(pv)
    _no_env(pv)


def _remove(*paths: str) -> Variant:
    """Remove scene nodes by name (nodes the scene never moves)."""

    def apply(pv: ParticipantView) -> None:
        for path in paths:
            pv.server.scene._handle_from_node_name[path].remove()

    return apply


def _screen_lines(pv: ParticipantView) -> None:
    """Every line node re-added as 1-pixel screen-space lines."""
    sc = pv.server.scene
    for handle in list(sc._handle_from_node_name.values()):
        if isinstance(handle, viser.LineSegmentsHandle):
            handle.thickness_units = "screen"
            handle.thickness = 1.0


def _material(material: str, *names: str) -> Variant:
    """Nodes drawn with another of viser's materials ("standard" is PBR, "toon5" Lambert-like
    in five bands)."""

    def apply(pv: ParticipantView) -> None:
        for name in names:
            handles = getattr(pv.scene, name)
            for h in handles if isinstance(handles, list) else [handles]:
                h.material = material

    return apply


VARIANTS: dict[str, tuple[Variant | None, str]] = {
    "full": (None, "the participant's scene as serve draws it"),
    "console_look": (
        "console",
        "the console's look (before this change: env map, CSM lights, "
        "shaded grid, translucent table)",
    ),  # type: ignore[dict-item]
    "no_links": (_hide("link_handles"), "the arm's link meshes hidden"),
    "opaque_links": (_opaque_links, "the arm's links all opaque (no translucent links)"),
    "no_table": (_remove("/table/top", "/table/grid", "/table/pedestal"), "table, grid, pedestal"),
    "no_grid": (_remove("/table/grid"), "the table's grid removed"),
    "standard_table": (_material("standard", "table"), "the table in the standard material"),
    "toon_links": (_material("toon5", "link_handles"), "the arm's links in the toon material"),
    "no_workspace": (_remove("/workspace"), "the workspace box's edges removed"),
    "no_depth": (_hide("footprints", "drop_lines"), "footprints and drop-lines hidden"),
    "no_drop_lines": (_hide("drop_lines"), "the drop-lines hidden"),
    "no_footprints": (_hide("footprints"), "the footprints hidden"),
    "no_target": (_hide("target", "target_ok", "halo", "flash"), "target shell, halo hidden"),
    "no_effector": (_hide("effector"), "the magenta cube and its edges hidden"),
    "screen_lines": (_screen_lines, "every line 1 px screen-space"),
    "no_lights": (_no_lights, "viser's default (CSM) lights off, env map kept"),
    "no_env": (_no_env, "viser's environment map off, lights kept"),
    "no_lights_env": (_no_lights_no_env, "lights and environment map off"),
    "no_overlays": ("overlays", "no heartbeat or e-stop HTML (no GUI messages)"),  # type: ignore[dict-item]
    "dpr_05": ("dpr:0.5", "the page at ?fixedDpr=0.5"),  # type: ignore[dict-item]
    "dpr_1": ("dpr:1", "the page at ?fixedDpr=1 (full resolution)"),  # type: ignore[dict-item]
    "msaa": ("msaa", "the page with viser's 4x multisampling (no PARTICIPANT_NO_MSAA_JS)"),  # type: ignore[dict-item]
    "background_quad": ("background_quad", "viser's background quad drawn (no culling script)"),  # type: ignore[dict-item]
}


def _moving(view: ViewState, t: float) -> ViewState:
    """The view at time ``t``: the desired and current cubes sliding 5 cm along y, the arm's
    first joint turning with them."""
    s = 0.05 * math.sin(2 * math.pi * 0.5 * t)
    shift = pin.SE3(np.eye(3), np.array([0.0, s, 0.0]))
    q = view.q.copy()
    q[0] += s
    desired = view.T_world_desired or view.T_world_effector
    return dataclasses.replace(
        view, q=q, T_world_desired=shift * desired, T_world_effector=shift * view.T_world_effector
    )


class Driven:
    """A participant view on a TCP port, drawn at 45 Hz from a moving view state."""

    def __init__(self, runtime: Runtime, view: ViewState, variant: str) -> None:
        self.port = free_port()
        self.server = viser.ViserServer(host="127.0.0.1", port=self.port, verbose=False)
        apply, _ = VARIANTS[variant]
        if apply == "console":
            # The participant's page drawn with the console's look (Scene(participant=False)).
            import app.console.participant_view as pvm

            real = pvm.Scene
            pvm.Scene = lambda server, robot, layout, participant: real(server, robot, layout)  # type: ignore[misc,assignment]
            try:
                self.pv = ParticipantView(self.server, runtime.robot, runtime.layout)
            finally:
                pvm.Scene = real  # type: ignore[misc]
        else:
            self.pv = ParticipantView(self.server, runtime.robot, runtime.layout)
        self.robot, self.layout = runtime.robot, runtime.layout
        self.data = self.robot.new_data()
        self.overlays = apply != "overlays"
        self.hidden = (apply(self.pv) or []) if callable(apply) else []
        self.view = view
        self._stop = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        t0 = time.monotonic()
        last_beat = 0.0
        hidden = self.hidden
        while not self._stop.wait(1.0 / VIEWER_HZ):
            if not self.server.get_clients():
                continue
            t = time.monotonic() - t0
            view = _moving(self.view, t)
            pin.framesForwardKinematics(self.robot.model, self.data, view.q)
            poses = [
                self.layout.T_world_base * self.data.oMf[v.frame_id] * v.T_frame_mesh
                for v in self.pv.scene.visuals
            ]
            if self.overlays:
                self.pv.draw(view, poses)
                if t - last_beat >= 0.1:
                    self.pv.heartbeat()
                    last_beat = t
            else:
                with self.server.atomic():
                    self.pv.scene.draw(view, poses)
            for h in hidden:
                h.visible = False

    def close(self) -> None:
        self._stop.set()
        self.server.stop()


class Bare:
    """One box on a bare viser server moved at 45 Hz (the baseline)."""

    def __init__(self, runtime: Runtime) -> None:
        layout = runtime.layout
        self.port = free_port()
        self.server = viser.ViserServer(host="127.0.0.1", port=self.port, verbose=False)
        self.server.scene.set_up_direction("+z")
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = (
            layout.eye_position_world,
            layout.look_at_world,
            (0, 0, 1),
        )
        cam.fov = float(np.radians(PARTICIPANT_FOV_DEG))
        p = layout.T_world_effector_start.translation
        self.box = self.server.scene.add_box(
            "/cubes/desired", color=DESIRED_RGB, dimensions=(DESIRED_SIZE_M,) * 3, position=p
        )
        self.p0 = p.copy()
        self._stop = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.wait(1.0 / VIEWER_HZ):
            if self.server.get_clients():
                s = 0.05 * math.sin(2 * math.pi * 0.5 * (time.monotonic() - t0))
                self.box.position = self.p0 + np.array([0.0, s, 0.0])

    def close(self) -> None:
        self._stop.set()
        self.server.stop()


#: The page variants that undo one of the participant page's scripts.
UNDONE_SCRIPT = {
    "msaa": PARTICIPANT_NO_MSAA_JS,
    "background_quad": PARTICIPANT_NO_BACKGROUND_QUAD_JS,
}


def fps(
    browser: Any,
    url: str,
    seconds: float,
    css: bool,
    shot: Path | None = None,
    scripts: tuple[str, ...] = (),
) -> float:
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.add_init_script(COUNT_HOOK)
    for script in scripts:  # the participant page's own head scripts, before viser's bundle
        page.add_init_script(script.removeprefix("<script>").removesuffix("</script>"))
    page.goto(url)
    page.wait_for_selector("canvas", timeout=180_000)
    if css:
        page.add_style_tag(content=PARTICIPANT_PAGE_CSS)
    page.wait_for_timeout(6000)  # the scene built, viser's adaptive resolution settled
    t0 = page.evaluate("() => { window.__wandRenders = []; return performance.now(); }")
    page.wait_for_timeout(seconds * 1000)
    frames, t1 = page.evaluate("() => [window.__wandRenders.length, performance.now()]")
    if shot is not None:
        page.screenshot(path=str(shot))
    page.close()
    return frames / ((t1 - t0) / 1000.0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--only", default=",".join(VARIANTS), help="comma-separated variants")
    parser.add_argument("--rounds", type=int, default=1, help="each variant this often (median)")
    parser.add_argument("--shots", type=Path, default=None, help="a screenshot per variant here")
    args = parser.parse_args()
    names = [n for n in args.only.split(",") if n]
    load_before = os.getloadavg()
    rows: list[tuple[str, float]] = []
    with tempfile.TemporaryDirectory() as tmp, chromium() as browser:
        runtime = Runtime(RuntimeConfig(db_path=Path(tmp) / "f.sqlite", participant="F01"))
        runtime.loop.step_n(3)
        view = runtime.view_state()
        assert view is not None
        view = dataclasses.replace(
            view,
            feedback=True,
            T_world_desired=view.T_world_effector,
            T_world_target=runtime.layout.T_world_effector_start
            * pin.SE3(np.eye(3), np.array([0.1, 0.05, 0.05])),
        )
        bare = Bare(runtime)
        rows.append(
            ("bare (first)", fps(browser, f"http://127.0.0.1:{bare.port}/", args.seconds, False))
        )
        measured: dict[str, list[float]] = {name: [] for name in names}
        for _ in range(args.rounds):
            for name in dict.fromkeys(names):  # interleaved: each round visits every variant
                driven = Driven(runtime, view, name)
                url = f"http://127.0.0.1:{driven.port}/"
                page_variant = VARIANTS[name][0]
                if isinstance(page_variant, str) and page_variant.startswith("dpr:"):
                    url += "?fixedDpr=" + page_variant.removeprefix("dpr:")
                try:
                    shot = None if args.shots is None else args.shots / f"{name}.png"
                    # These pages come from bare viser servers: serve's page's scripts, after
                    # HIDE_RENDERER_NOTICE (the probe reads the renderer name it records),
                    # less the one this variant undoes.
                    undone = UNDONE_SCRIPT.get(str(page_variant))
                    scripts = (
                        HIDE_RENDERER_NOTICE,
                        *(s for s in PARTICIPANT_SCRIPTS if s is not undone),
                    )
                    measured[name].append(fps(browser, url, args.seconds, True, shot, scripts))
                finally:
                    driven.close()
                print(f"{name}: {measured[name][-1]:.1f} frames/s", file=sys.stderr, flush=True)
        rows += [(name, float(np.median(values))) for name, values in measured.items()]
        rows.append(
            ("bare (last)", fps(browser, f"http://127.0.0.1:{bare.port}/", args.seconds, False))
        )
        bare.close()
        runtime.close()
    load_after = os.getloadavg()
    bare_fps = (rows[0][1] + rows[-1][1]) / 2.0
    full = dict(rows).get("full")
    print(
        f"\nbenchmarks/participant_frames.py: frames drawn per second at 1280x800, {args.seconds:g}"
        f" s each, median of {args.rounds} interleaved round(s), Chromium {CHROMIUM} (SwiftShader);"
        f" load average {load_before[0]:.2f} before, "
        f"{load_after[0]:.2f} after (2 CPUs, shared)"
    )
    print(f"{'variant':<16}{'frames/s':>9}{'vs bare':>9}{'vs full':>9}  what")
    for name, value in rows:
        what = VARIANTS[name][1] if name in VARIANTS else "one box, bare viser"
        vs_full = f"{value / full:>8.2f}x" if full else f"{'':>9}"
        print(f"{name:<16}{value:>9.1f}{value / bare_fps:>8.2f}x{vs_full}  {what}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
