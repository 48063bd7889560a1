"""Registration in a real serve: the simulated Motive's tool held on the arm's effector."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import numpy as np
import pinocchio as pin
import pytest

from app.data.storage import Store
from app.experiment.frames import position_wxyz_from_se3
from app.inputs import motive_sim as ms
from app.inputs.natnet import T_TRACKER_MOTIVE_YUP
from tests.conftest import wait_for

pytestmark = pytest.mark.e2e

#: The known answer: the tracker frame in W.
T_WORLD_TRACKER = pin.SE3(pin.utils.rpyToMatrix(0.15, -0.1, 0.6), np.array([0.9, -0.4, 0.25]))
#: The tool's tip in its rigid body's frame (Motive's pivot not at the tip), m.
TIP_M = np.array([0.0, 0.0, -0.12])
#: The tool's orientation in the tracker frame while it is held.
R_TRACKER_TOOL = pin.utils.rpyToMatrix(0.3, 0.2, -0.4)
BODY_ID = 4


class Tool:
    """The tracked tool: streams its body, at 100 Hz, so its tip sits at ``tip_world``
    (plus 0.2 mm of noise per frame), seen through ``T_WORLD_TRACKER``. While ``on_effector``
    the tip follows the robot's effector (read from serve's state), as a hand holding it
    there would."""

    def __init__(self, sim: ms.MotiveSim, api: str) -> None:
        self.sim = sim
        self.api = api
        self.tip_world: np.ndarray | None = None
        self.on_effector = False
        self._stop = threading.Event()
        # tip_world and on_effector change together: the follower's answer to a request sent
        # while on_effector held must not overwrite a tip set after it was cleared.
        self._lock = threading.Lock()
        self._rng = np.random.default_rng(7)
        self._threads = [
            threading.Thread(target=self._stream, daemon=True),
            threading.Thread(target=self._follow, daemon=True),
        ]
        self._n = 0

    def __enter__(self) -> Tool:
        for thread in self._threads:
            thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=5)

    def body_in_motive(self, tip_world: np.ndarray) -> ms.RigidBodySample:
        tip_tracker = T_WORLD_TRACKER.inverse().act(tip_world)
        tip_tracker = tip_tracker + self._rng.normal(0.0, 0.0002, 3)
        T_tracker_body = pin.SE3(R_TRACKER_TOOL, tip_tracker - R_TRACKER_TOOL @ TIP_M)
        T_motive_body = T_TRACKER_MOTIVE_YUP.inverse() * T_tracker_body
        p, wxyz = position_wxyz_from_se3(T_motive_body)
        return ms.RigidBodySample(BODY_ID, tuple(p), (wxyz[1], wxyz[2], wxyz[3], wxyz[0]))

    def _follow(self) -> None:
        with httpx.Client(base_url=self.api, timeout=5) as client:
            while not self._stop.wait(0.02):
                if self.on_effector:
                    state = client.get("/api/state").json()
                    with self._lock:
                        if self.on_effector:
                            self.tip_world = np.array(state["effector"]["position_m"])

    def hold_at(self, tip_world: np.ndarray) -> None:
        """Stop following the effector and hold the tip at ``tip_world``."""
        with self._lock:
            self.on_effector = False
            self.tip_world = tip_world

    def _stream(self) -> None:
        while not self._stop.wait(0.01):
            if self.tip_world is not None:
                self._n += 1
                self.sim.send(ms.frame_of_data(self._n, [self.body_in_motive(self.tip_world)]))


@pytest.fixture
def motive() -> Iterator[ms.MotiveSim]:
    with ms.MotiveSim([ms.RigidBodyModel("tool", BODY_ID)]) as sim:
        yield sim


def _flags(sim: ms.MotiveSim) -> tuple[str, ...]:
    host, port = sim.address
    return (
        "--input", "natnet", "--natnet-server", host, "--natnet-port", str(port),
        "--natnet-local", "127.0.0.1", "--rigid-body", "tool",
    )  # fmt: skip


def _effector(api: str) -> np.ndarray:
    return np.array(httpx.get(f"{api}/api/state").json()["effector"]["position_m"])


def test_the_console_registers_the_tracker_and_the_next_serve_reuses_it(
    motive: ms.MotiveSim, serve_factory: Callable[..., Any]
) -> None:
    serve = serve_factory(*_flags(motive))
    api = serve.api_url
    with Tool(motive, api) as tool:
        r = httpx.post(f"{api}/api/registration/start", json={"points": 4, "tip_m": TIP_M.tolist()})
        assert r.status_code == 200, r.text
        # A trial cannot start while the registration is in progress.
        refused = httpx.post(f"{api}/api/trial/start", json={"force": True})
        assert refused.status_code == 409 and "registration" in refused.json()["detail"]
        # Too early: the arm is still on its way to the first pose.
        tool.on_effector = True  # the experimenter holds the tip on the effector from now on
        early = httpx.post(f"{api}/api/registration/point", json={})
        assert early.status_code == 409 and "not at the registration pose" in early.text
        poses = []
        for k in range(4):
            assert wait_for(
                lambda: httpx.get(f"{api}/api/registration").json()["procedure"]["arm_settled"],
                timeout_s=40,
            ), f"the arm never reached pose {k + 1}"
            status = httpx.get(f"{api}/api/registration").json()["procedure"]
            assert status["pose_index"] == k
            poses.append(status["pose_m"])
            # The arm still creeps inside the settled band (its approach is exponential) and
            # the tool follows it through 20 ms polls; the fit's rotation, taken over a few
            # cm and read at the workspace's corners 1 m away, magnifies a 0.1 mm lag tenfold:
            # hold until the arm is all but still (0.3 mm from the pose: it creeps at 0.15
            # mm/s), then for the averaging window. A fixed 1.2 s hold (the arm 1 mm out,
            # creeping at 0.5 mm/s) put a corner 1.2 mm off in a slow period.
            assert wait_for(
                lambda: (
                    httpx.get(f"{api}/api/registration").json()["procedure"]["arm_error_m"] < 0.0003
                ),
                timeout_s=30,
            ), f"the arm never came within 0.3 mm of pose {k + 1}"
            threading.Event().wait(0.5)
            r = httpx.post(f"{api}/api/registration/point", json={})
            assert r.status_code == 200, r.text
        # The arm went to 4 distinct poses spread in all three axes.
        assert np.linalg.matrix_rank(np.diff(np.array(poses), axis=0)) == 3
        fit = r.json()["procedure"]["fit"]
        assert fit is not None and fit["n_points"] == 4 and not fit["flagged"]
        assert fit["rms_m"] < 0.001 and len(fit["residuals_m"]) == 4
        # The fit recovers the known transform within 1 mm over the workspace.
        T_fit = np.array(fit["matrix"])
        corners = np.array(
            [[x, y, z, 1] for x in (0.2, 0.9) for y in (-0.35, 0.7) for z in (-0.25, 0.7)]
        )
        tracker_pts = (np.linalg.inv(T_WORLD_TRACKER.homogeneous) @ corners.T).T
        error = (tracker_pts @ T_fit.T)[:, :3] - corners[:, :3]
        assert np.max(np.linalg.norm(error, axis=1)) < 0.001
        accepted = httpx.post(f"{api}/api/registration/accept")
        assert accepted.status_code == 200, accepted.text
        tracker = accepted.json()["in_force"]["tracker"]
        assert tracker["origin"] == "accepted" and not tracker["flagged"]
        # From now on the tool's poses reach the session through the registration: the hand
        # is where the tool's body is in W.
        tool.hold_at(np.array([0.45, 0.05, 0.15]))
        assert tool.tip_world is not None
        body_world = tool.tip_world - T_WORLD_TRACKER.rotation @ R_TRACKER_TOOL @ TIP_M
        assert wait_for(
            lambda: (
                np.linalg.norm(
                    np.array(httpx.get(f"{api}/api/state").json()["hand"]["position_m"])
                    - body_world
                )
                < 0.002
            )
        ), (httpx.get(f"{api}/api/state").json()["hand"], body_world.tolist())
        assert httpx.post(f"{api}/api/trial/start", json={"force": True}).status_code == 200
    serve.stop()

    # The next serve on this database uses it at once and says when it was accepted.
    second = serve_factory(*_flags(motive), "--db", str(serve.db_path))
    reused = httpx.get(f"{second.api_url}/api/registration").json()["in_force"]["tracker"]
    assert reused["origin"] == "reused from session 1"
    # Both starts say what is in force (the first: nothing yet, in a new database).
    assert "registration: none in force" in serve.output()
    assert f"database {serve.db_path} (a new file)" in serve.output()
    said = second.output()
    assert "registration (tracker): reused from session 1, accepted " in said
    assert f"database {serve.db_path};" in said and "FLAGGED" not in said
    assert reused["accepted_wall"] == pytest.approx(tracker["accepted_wall"])
    assert reused["worst_m"] == pytest.approx(fit["worst_m"])
    np.testing.assert_allclose(reused["matrix"], fit["matrix"], atol=1e-12)
    second.stop()
    with Store(serve.db_path) as store:
        rows = store.registrations()
        events = [e for e in store.events() if e.kind == "registration_accepted"]
    assert sorted(r.session_id for r in rows if r.frame == "tracker") == [1, 2]
    assert len(events) == 1 and events[0].detail["registration"]["n_points"] == 4


def test_a_fit_over_the_threshold_is_flagged_before_a_trial(
    serve_factory: Callable[..., Any],
) -> None:
    """Marked points given by a script (no tracker, no arm motion), one of them 2 cm off."""
    serve = serve_factory("--registration-threshold-mm", "5")
    api = serve.api_url
    assert httpx.post(f"{api}/api/registration/point", json={}).status_code == 409
    assert httpx.post(f"{api}/api/registration/start", json={"points": 7}).status_code == 422
    assert httpx.post(f"{api}/api/registration/start").status_code == 200
    world = np.array([[0.4, 0.0, 0.1], [0.6, 0.1, 0.1], [0.5, 0.3, 0.2], [0.4, 0.2, 0.35]])
    tracker = (
        T_WORLD_TRACKER.inverse().rotation @ world.T
    ).T + T_WORLD_TRACKER.inverse().translation
    tracker[2] += [0.02, 0.0, 0.0]
    bad = httpx.post(f"{api}/api/registration/point", json={"world_m": [0.4, 0.0]})
    assert bad.status_code == 422
    for w, p in zip(world, tracker, strict=True):
        body = {"world_m": w.tolist(), "tracker_m": p.tolist()}
        assert httpx.post(f"{api}/api/registration/point", json=body).status_code == 200
    fit = httpx.post(f"{api}/api/registration/fit").json()["procedure"]["fit"]
    assert fit["flagged"] and fit["worst_m"] > 0.005 and fit["worst_index"] in range(4)
    assert httpx.post(f"{api}/api/registration/accept").status_code == 200
    state = httpx.get(f"{api}/api/state").json()
    assert state["registration"]["in_force"]["tracker"]["flagged"] is True
    refused = httpx.post(f"{api}/api/trial/start", json={"force": True})
    assert refused.status_code == 409
    assert "over 5.0 mm" in refused.json()["detail"]
    assert httpx.post(f"{api}/api/registration/acknowledge").status_code == 200
    assert httpx.post(f"{api}/api/trial/start", json={"force": True}).status_code == 200
    serve.stop()
    # The next serve reuses it, flagged again (an acknowledgement holds for one run), and
    # says so at its start rather than at the first refused trial.
    second = serve_factory("--registration-threshold-mm", "5", "--db", str(serve.db_path))
    said = second.output()
    assert "registration (tracker): reused from session 1" in said
    assert "FLAGGED (over 5.0 mm): trials are refused until it is redone or acknowledged" in said
    refused = httpx.post(f"{second.api_url}/api/trial/start", json={"force": True})
    assert refused.status_code == 409 and "over 5.0 mm" in refused.json()["detail"]
    second.stop()
