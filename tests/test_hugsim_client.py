"""EcoHugsimClient (adapters/hugsim_client.py) against a local HUGSIM challenge server.

The server (http.server in a thread on a free 127.0.0.1 port, started and stopped here) answers
the three endpoints as HUGSIM's closed-loop server does (POST /reset, GET /get_current_state,
POST /execute_action with {"plan_traj": JSON, "transaction_id"}; pickled answers {done,
cur_scene_done, state: {obs, info}}; after a scene's last step it switches to the next scene and
answers that scene's first state with cur_scene_done). It replays two real nuScenes scenes of
the shared logs at 0.25 s steps with HUGSIM's info fields, each scene's clock starting at 0.
"""

import json
import pickle
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

pytest.importorskip("hugsim_client")

import hugsim_client.client  # noqa: E402

from eco_jax.adapters import HugsimAdapter  # noqa: E402
from eco_jax.adapters.hugsim_client import EcoHugsimClient  # noqa: E402
from eco_jax.data.logs import interpolate_poses  # noqa: E402
from eco_jax.frames import to_ego, to_hugsim  # noqa: E402

from . import helpers  # noqa: E402

STEP = 0.25  # s between HUGSIM steps (4 Hz)
SCENES = (("nuscenes_scene-0103", 2.0, 9), ("nuscenes_scene-0655", 3.0, 4))  # name, start, steps


def _scenes():
    logs = {lg.name: lg for lg in helpers.real_logs()}
    if not all(name in logs for name, _, _ in SCENES):
        pytest.skip("the shared nuScenes logs are not here")
    return [(name, logs[name], t0, steps) for name, t0, steps in SCENES]


def _pose(log, t):
    return np.asarray(interpolate_poses(log.times, log.ego_pose, np.atleast_1d(t))[0])


class Replay:
    """HUGSIM's env handler, replaying logs: scene i, step j at scene time j * STEP."""

    def __init__(self, scenes):
        self.scenes, self.received, self.lock = scenes, [], threading.Lock()
        self.reset()

    def reset(self):
        self.scene, self.step, self.done, self.scene_done = 0, 0, False, False

    def info(self):
        name, log, t0, _ = self.scenes[self.scene]
        t = self.step * STEP
        X, Y, yaw = _pose(log, t0 + t)[0]
        v = np.linalg.norm(_pose(log, t0 + t + 0.1)[0, :2] - _pose(log, t0 + t)[0, :2]) / 0.1
        return {  # HUGSIM's fields; ego_pos in its x right / y down / z forward world frame
            "ego_pos": np.array([-Y, 0.0, X]),
            "ego_rot": np.array([0.0, -yaw, 0.0]),
            "ego_velo": v,
            "ego_steer": 0.0,
            "accelerate": 0.0,
            "timestamp": t,
            "command": 2,
            "ego_box": np.array([X, Y, 0.0, 4.0, 1.8, 1.5, yaw]),
            "obj_boxes": [],
            "collision": False,
            "rc": 0.0,
            "scene_token": name,
        }

    def state(self):
        obs = {"rgb": {"CAM_FRONT": np.zeros((2, 2, 3), np.uint8)}}
        return {
            "done": self.done,
            "cur_scene_done": self.scene_done,
            "state": {"obs": obs, "info": self.info()},
        }

    def execute(self, plan):
        self.received.append((self.scene, self.step, plan))
        self.step += 1
        self.scene_done = self.step >= self.scenes[self.scene][3]
        if self.scene_done and self.scene + 1 < len(self.scenes):
            self.scene, self.step = self.scene + 1, 0
            answer = dict(self.state(), cur_scene_done=True)
            self.scene_done = False
            return answer
        self.done = self.scene_done
        return self.state()


def _handler(replay: Replay):
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args):  # quiet
            pass

        def _send(self, body: bytes, kind="application/octet-stream"):
            self.send_response(200)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):
            if self.path != "/get_current_state":
                return self.send_error(404)
            with replay.lock:
                self._send(pickle.dumps(replay.state()))

        def do_POST(self):
            body = self.rfile.read(int(self.headers.get("Content-Length", 0)) or 0)
            with replay.lock:
                if self.path == "/reset":
                    replay.reset()
                    return self._send(b'{"success": true}', "application/json")
                if self.path == "/execute_action":
                    req = json.loads(body)
                    data = json.loads(req["plan_traj"])  # as HUGSIM's server decodes it
                    plan = np.array(data["data"], dtype=data["dtype"]).reshape(data["shape"])
                    return self._send(pickle.dumps(replay.execute(plan)))
            self.send_error(404)

    return Handler


@pytest.fixture
def server():
    replay = Replay(_scenes())
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _handler(replay))
    thread = threading.Thread(
        target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True
    )
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}", replay
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(5)


@pytest.fixture
def no_space_server(monkeypatch):
    """Record, instead of run, HugsimClient's port-7860 server start."""
    calls = []
    monkeypatch.setattr(hugsim_client.client, "_huggingface_space_action", lambda: calls.append(1))
    monkeypatch.delenv("IN_HF_SPACE", raising=False)
    return calls


def _agent_plan(info, scenes, rng):
    """The agent: the scene's recorded future (6 x 0.5 s) plus AR(1) noise growing with the
    horizon (0.4 m at 3 s), in HUGSIM's frame."""
    log, t0 = next((lg, t0) for name, lg, t0, _ in scenes if name == info["scene_token"])
    now = _pose(log, t0 + info["timestamp"])[0]
    fut = np.asarray(to_ego(_pose(log, t0 + info["timestamp"] + 0.5 * np.arange(1, 7)), now))
    e = np.zeros((6, 2))
    for i, w in enumerate(rng.standard_normal((6, 2))):
        e[i] = (0.5 * e[i - 1] if i else 0.0) + w
    return np.asarray(to_hugsim(fut[:, :2] + 0.4 * e * (np.arange(1, 7) / 6)[:, None]))


def test_construction_starts_no_port_7860_server(no_space_server):
    hugsim_client.HugsimClient("http://127.0.0.1:9")  # the base class would start it
    assert no_space_server == [1]
    EcoHugsimClient("http://127.0.0.1:9")
    assert no_space_server == [1]  # ours did not
    import os

    assert "IN_HF_SPACE" not in os.environ  # and the environment is as it was
    EcoHugsimClient("http://127.0.0.1:9", hf_space=True)  # inside a Space, on request
    assert no_space_server == [1, 1]


@pytest.mark.slow
def test_refines_with_the_executed_history_and_resets_at_scene_change(server, no_space_server):
    url, replay = server
    client = EcoHugsimClient(url)
    client.reset_env()
    state = client.get_current_state()
    rng, given = np.random.default_rng(0), []
    while not state.done:
        plan = _agent_plan(state.state.info, replay.scenes, rng)
        given.append((state.state.info, plan))
        state = client.execute_action(plan)
    assert len(replay.received) == len(given) == sum(s[3] for s in replay.scenes)
    ref, hist_used = HugsimAdapter(), 0
    for (scene, step, sent), (info, plan) in zip(replay.received, given, strict=True):
        assert info["scene_token"] == replay.scenes[scene][0] and info["timestamp"] == step * STEP
        np.testing.assert_array_equal(sent[-1], plan[-1])  # the endpoint, bit for bit
        if step == 0:
            ref.reset()  # a new scene: no history from the last one
        ref.observe(info)
        hist, mask = ref.history()
        np.testing.assert_allclose(sent, ref.refine_plan(plan), atol=1e-9)
        alone = HugsimAdapter()  # the same plan refined without any past
        alone.observe(info)
        no_past = alone.refine_plan(plan)
        if step == 0:
            assert not mask.any()
            np.testing.assert_allclose(sent, no_past, atol=1e-9)  # reset at the scene change
        if mask.all():
            hist_used += 1
            assert np.abs(sent - no_past).max() > 1e-3  # the history changed the answer
        assert np.abs(sent - plan).max() > 1e-3  # ECO did refine
    assert hist_used >= 5


def test_unrefinable_plans_are_sent_as_given(server, no_space_server):
    url, replay = server
    client = EcoHugsimClient(url)
    short = np.array([[0.0, 2.0], [0.1, 4.0]])
    client.execute_action(short)  # no state seen yet, and too short anyway
    client.get_current_state()
    bad = np.array([[0.0, 2.0], [np.nan, 4.0], [0.0, 6.0]])
    client.execute_action(bad)
    client.execute_action(short.astype(np.float32))
    np.testing.assert_array_equal(replay.received[0][2], short)
    np.testing.assert_array_equal(replay.received[1][2], bad)
    assert replay.received[2][2].dtype == np.float32
    np.testing.assert_array_equal(replay.received[2][2], short.astype(np.float32))
