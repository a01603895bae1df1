"""physmbrl replay: the HTML replay rendered in a real browser, the loopback-only server, the CLI."""

from __future__ import annotations

import ipaddress
import os
import socket
import subprocess
import tempfile
import urllib.request
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest

from physmbrl.cli import main
from physmbrl.physics.trajectory import simulate
from physmbrl.physics.system import load_system
from physmbrl.tasks import SwingUpTask
from physmbrl.viz import (ReplayScene, ghost_starts, imagine_segments, replay_scene, rollout_errors,
                          simulator_step_fn, start_server)

CHROMIUM = "/usr/bin/chromium"
W, H = 640, 480


def screenshot(html: Path, png: Path) -> np.ndarray:
    """Render ``html`` in headless Chromium (software WebGL) and return the RGB pixels."""
    return screenshot_url(html.resolve().as_uri(), png)


def screenshot_url(url: str, png: Path) -> np.ndarray:
    from PIL import Image

    with tempfile.TemporaryDirectory() as profile:
        cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={profile}", f"--window-size={W},{H}", "--virtual-time-budget=1500",
               "--hide-scrollbars", f"--screenshot={png}", url]
        r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=120)
    assert png.is_file(), f"chromium wrote no screenshot (rc {r.returncode}): {r.stdout[-2000:]!r}"
    return np.asarray(Image.open(png).convert("RGB")).astype(int)


def scene_commands(html: Path) -> list[bytes]:
    """The msgpack meshcat commands embedded in a replay HTML file."""
    import base64
    body = html.read_text().split("var physmbrl_commands = [", 1)[1].split("];", 1)[0]
    return [base64.b64decode(x.strip().strip('"')) for x in body.split(",") if x.strip()]


def orange_pixels(img):  # the URDFs' first-link colour (0.85, 0.33, 0.10), shaded
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (r > 140) & (r - g > 60) & (g - b > 20)


def blue_pixels(img):  # the URDFs' second-link colour (0.00, 0.45, 0.74), shaded
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (b > 140) & (b - r > 80) & (g - r > 40)


def robot_pixels(img):
    """Either link's colour: at some frames of the animation (q2 near pi) the second link lies in
    front of the first and hides it, and which frame the screenshot catches depends on the load."""
    return orange_pixels(img) | blue_pixels(img)


def violet_pixels(img):  # the ghosts' translucent violet over the light background
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (b - g > 50) & (r - g > 30)


def unpacked(html: Path) -> list[dict]:
    import umsgpack
    return [umsgpack.unpackb(c) for c in scene_commands(html)]


def node_commands(cmds: list[dict], path: str) -> dict:
    """The last set_object / set_transform of node ``path`` (the 4x4 transform as an array)."""
    out = {}
    for c in cmds:
        if c.get("path") == path and c["type"] in ("set_object", "set_transform"):
            out[c["type"]] = c
    if "set_transform" in out:
        out["T"] = np.array(out["set_transform"]["matrix"], float).reshape(4, 4).T  # column-major
    return out


def project(cmds: list[dict], p) -> tuple[float, float]:
    """Pixel (column, row) of world point ``p`` in the W x H screenshot, from the recorded camera
    (position in the frame of meshcat's camera parent, rotated +90 deg about x; it looks at the
    origin) and the shift of /meshcat, for the side view (x right, z up)."""
    shift = node_commands(cmds, "/meshcat")["T"][:3, 3]
    a, b, c = [x["value"] for x in cmds if x["type"] == "set_property" and x["path"].endswith("<object>")
               and x["property"] == "position"][-1]
    fov = [x["value"] for x in cmds if x["type"] == "set_property" and x["property"] == "fov"][-1]
    cam = np.array([a, -c, b])
    rel = np.asarray(p, float) + shift
    depth = (cam - rel) @ cam / np.linalg.norm(cam)
    scale = (H / 2) / (depth * np.tan(np.radians(fov) / 2))
    return W / 2 + rel[0] * scale, H / 2 - rel[2] * scale


def dump_dom(html: Path) -> str:
    with tempfile.TemporaryDirectory() as profile:
        cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={profile}", f"--window-size={W},{H}", "--virtual-time-budget=1500",
               "--dump-dom", html.resolve().as_uri()]
        return subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, timeout=120).stdout.decode()


def near(img, rgb, tol):
    return (np.abs(img - np.array(rgb)).max(axis=2) <= tol)


def grid_pixels(img):
    """The grid's thin light-grey lines (antialiased over one or two pixels) on the page's background."""
    dark = np.array([0xf4, 0xf5, 0xf7]) - img
    return (dark.min(axis=2) >= 6) & (dark.max(axis=2) <= 40) & (np.ptp(img, axis=2) <= 12)


SCENE_ROWS = slice(62, H - 62)  # the overlay's boxes (info line, legend) lie in the top and bottom eighths


@pytest.fixture(scope="module")
def acrobot_scene(tmp_path_factory):
    """An acrobot trajectory with two ghosts from a deliberately wrong model (RK2, dt x 1.5)."""
    d = tmp_path_factory.mktemp("replay")
    s = load_system("acrobot")
    task = SwingUpTask(s)
    tr = simulate(s, 150, "sine", 0, q0=[2.0, 0.5])
    segs = ghost_starts(150, 2, 60)
    wrong = simulator_step_fn(s, task, dt=1.5 * s.dt, integrator="rk2")
    ghosts = imagine_segments(wrong, task, tr["q"], tr["v"], tr["action"], segs)
    rewards = task.reward(tr["q"][1:], tr["v"][1:])
    scene, info = replay_scene(s, tr["q"], tr["dt"], ghosts, 2, rewards=rewards)
    html = d / "acrobot.html"
    scene.save_html(html)
    solo = d / "solo.html"  # the same trajectory without ghosts
    replay_scene(s, tr["q"], tr["dt"])[0].save_html(solo)
    empty = d / "empty.html"
    ReplayScene(s).save_html(empty)  # same viewer, camera and page, no robot
    return {"dir": d, "html": html, "solo": solo, "empty": empty, "info": info, "ghosts": ghosts, "traj": tr,
            "system": s, "scene": scene}


def test_ghost_segments_cover_the_trajectory_staggered():
    segs = ghost_starts(100, 2, 16)
    for j in range(2):
        mine = sorted((s, L) for g, s, L in segs if g == j)
        assert mine[0][0] == 0 and sum(L for _, L in mine) == 100
        assert all(a + L == b for (a, L), (b, _) in zip(mine, mine[1:]))  # contiguous
        assert max(L for _, L in mine) <= 16
    assert sorted({s for g, s, _ in segs if g == 1} - {0})[0] == 8  # shifted by horizon / N


def test_exact_model_ghosts_coincide_with_truth(acrobot_scene):
    """With the true RK4 step as the 'model', imagined states equal the true ones."""
    s, tr = acrobot_scene["system"], acrobot_scene["traj"]
    task = SwingUpTask(s)
    exact = simulator_step_fn(s, task)
    ghosts = imagine_segments(exact, task, tr["q"], tr["v"], tr["action"], ghost_starts(150, 3, 20))
    err = rollout_errors(s, tr["q"], tr["v"], ghosts)
    assert err["state_error"].max() < 1e-9 and err["energy_error"].max() < 1e-9
    wrong = rollout_errors(s, tr["q"], tr["v"], acrobot_scene["ghosts"])
    assert wrong["state_error"][0] == 0 and wrong["state_error"][-1] > 1e-2  # and a wrong model drifts


def test_html_is_self_contained(acrobot_scene):
    text = acrobot_scene["html"].read_text()
    assert "MeshCat.Viewer" in text and "handle_command_bytearray" in text
    assert "<script src" not in text.lower() and "<link" not in text.lower()
    assert 'fetch("http' not in text and "ws://" not in text.split("var physmbrl_commands")[1]
    assert acrobot_scene["info"]["frames"] == 76 and acrobot_scene["info"]["fps"] == pytest.approx(50)


@pytest.mark.skipif(not os.path.exists(CHROMIUM),
                    reason=f"{CHROMIUM} is absent (scripts/setup.sh installs Debian's chromium when run as root "
                           "with apt-get available)")
def test_html_replay_renders_robot_and_ghosts_in_chromium(acrobot_scene):
    d = acrobot_scene["dir"]
    empty = screenshot(acrobot_scene["empty"], d / "empty.png")
    solo = screenshot(acrobot_scene["solo"], d / "solo.png")
    img = screenshot(acrobot_scene["html"], d / "acrobot.png")
    assert img.shape == solo.shape == empty.shape == (H, W, 3)
    # The empty scene is the bare page: none of the robot's or the ghosts' colours.
    assert robot_pixels(empty).sum() == 0 and violet_pixels(empty).sum() == 0
    for shot in (solo, img):
        changed = (np.abs(shot - empty).max(axis=2) > 40).mean()
        assert changed > 0.003, f"only {changed:.2%} of the pixels differ from the empty scene"
    # counted between the overlay's boxes: the legend's swatches have the robot's and ghosts' colours
    assert robot_pixels(solo[SCENE_ROWS]).sum() > 100, "the robot (URDF orange and blue links) is not in the screenshot"
    assert violet_pixels(solo).sum() == 0
    assert violet_pixels(img[SCENE_ROWS]).sum() > 100, "no translucent violet ghost in the screenshot"
    cmds = unpacked(acrobot_scene["html"])
    for shot in (solo, img):
        # The pivot: a dark disc (0.05 m) where the URDF puts the root joint (the world origin).
        col, row = project(cmds, [0.0, 0.0, 0.0])
        r0, c0 = int(round(row)), int(round(col))
        patch = shot[r0 - 2:r0 + 3, c0 - 2:c0 + 3]
        assert (patch.max(axis=2) < 70).mean() > 0.8, f"no dark pivot at pixel ({c0}, {r0}): {patch.tolist()}"
        # The floor: rows of its grey across the picture, below every pixel of the robot.
        floor_rows = np.flatnonzero(near(shot, (0x8e, 0x93, 0x9b), 14).mean(axis=1) > 0.5)
        robot_rows = np.flatnonzero(robot_pixels(shot[SCENE_ROWS]).any(axis=1)) + SCENE_ROWS.start
        assert len(floor_rows) >= 2, "no floor in the screenshot"
        assert floor_rows.min() > robot_rows.max(), (floor_rows.min(), robot_rows.max())
        # The grid: long light lines behind the robot.
        grid = grid_pixels(shot[SCENE_ROWS])
        assert (grid.mean(axis=0) > 0.5).sum() >= 3 and (grid.mean(axis=1) > 0.5).sum() >= 3
        # The info box (top left): dark text on a light box.
        box = shot[34:58, 12:300]
        assert (box.max(axis=2) < 90).sum() > 150, "no overlay text in the top left corner"
    assert grid_pixels(empty[SCENE_ROWS]).sum() == 0 and (empty[34:58, 12:300].max(axis=2) < 90).sum() == 0


@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} is absent")
def test_html_overlay_shows_time_step_and_reward_as_the_animation_plays(acrobot_scene):
    """After 1.5 s of (virtual) time the overlay shows a later step, and the reward there is the
    task's reward of the true state reached at that step."""
    import re

    s, tr = acrobot_scene["system"], acrobot_scene["traj"]
    task = SwingUpTask(s)
    dom = dump_dom(acrobot_scene["html"])
    info = re.search(r'<div id="physmbrl-info"[^>]*data-step="(\d+)"[^>]*>([^<]*)</div>', dom)
    assert info, dom[-3000:]
    k = int(info.group(1))
    text = info.group(2)
    assert k > 0 and k % 2 == 0, text  # it moved on; 100 Hz steps shown at 50 fps: every second step
    m = re.fullmatch(r"t (\S+) s +step +(\d+) / 150 +reward (\S+) +return (\S+)", text)
    assert m, text
    assert int(m.group(2)) == k and float(m.group(1)) == pytest.approx(k * 0.01, abs=0.006)
    r = [task.reward(tr["q"][j], tr["v"][j]) for j in range(1, k + 1)]
    assert float(m.group(3)) == pytest.approx(r[-1], abs=6e-4)
    assert float(m.group(4)) == pytest.approx(sum(r), abs=6e-3)
    legend = re.search(r'<div id="physmbrl-legend"[^>]*>(.*?)</div>\s*</div>', dom, re.S).group(1)
    assert "true (simulator)" in legend and "imagined (learned model)" in legend
    assert "background:rgba(217,84,26,1.00)" in legend and "background:rgba(0,115,189,1.00)" in legend
    solo = dump_dom(acrobot_scene["solo"])  # no ghosts, no rewards: no ghost entry, no reward
    assert "imagined" not in solo.split('id="physmbrl-legend"')[1] and "reward" not in solo.split('id="physmbrl-info"')[1].split("</div>")[0]


def _urdf_root_joint(path: Path) -> dict:
    """The joint whose parent is the world link, read from the URDF's XML."""
    import xml.etree.ElementTree as ET
    root = ET.parse(path).getroot()
    j = next(j for j in root.findall("joint") if j.find("parent").get("link") == "world" and j.get("type") != "fixed")
    origin = j.find("origin")
    lim = j.find("limit")
    return {"type": j.get("type"), "xyz": np.array([float(x) for x in origin.get("xyz").split()]),
            "axis": np.array([float(x) for x in j.find("axis").get("xyz").split()]),
            "lower": float(lim.get("lower")), "upper": float(lim.get("upper"))}


def test_pivot_marker_sits_on_the_root_joint_along_its_axis(acrobot_scene):
    s = acrobot_scene["system"]
    urdf = _urdf_root_joint(s.path)
    assert urdf["type"] == "revolute"
    cmds = unpacked(acrobot_scene["html"])
    pivot = node_commands(cmds, "/meshcat/fixtures/pivot0")
    geo = pivot["set_object"]["object"]["geometries"][0]
    assert geo["type"] == "CylinderGeometry" and geo["radiusTop"] > 0.04 and geo["height"] > 0.04  # covers the links' ends
    np.testing.assert_allclose(pivot["T"][:3, 3], urdf["xyz"], atol=1e-9)
    np.testing.assert_allclose(pivot["T"][:3, 1], urdf["axis"], atol=1e-9)  # three.js cylinders run along local y
    assert not node_commands(cmds, "/meshcat/fixtures/pivot1")  # the elbow moves: no fixed pivot there
    assert not node_commands(cmds, "/meshcat/fixtures/rail0")


def test_floor_lies_below_the_lowest_point_and_grid_is_behind(acrobot_scene):
    tr = acrobot_scene["traj"]
    q1, q2 = tr["q"][:, 0], tr["q"][:, 1]
    # link tips of the acrobot (1 m links along +z at q = 0, turning about +y): z = cos
    zs = np.concatenate([np.cos(q1), np.cos(q1) + np.cos(q1 + q2), [0.0]])
    cmds = unpacked(acrobot_scene["html"])
    floor = node_commands(cmds, "/meshcat/fixtures/floor")
    box = floor["set_object"]["object"]["geometries"][0]
    top = floor["T"][2, 3] + box["depth"] / 2  # the box's local z is world z
    assert zs.min() - 0.25 < top < zs.min() - 0.02 - 0.01  # below the 0.04 m thick links' corners
    assert box["width"] > 4.0  # wider than the picture (the swept square is 4 m wide)
    grid = node_commands(cmds, "/meshcat/fixtures/grid")["set_object"]["object"]
    assert grid["object"]["type"] == "LineSegments"
    pos = np.frombuffer(grid["geometries"][0]["data"]["attributes"]["position"]["array"].data, np.float32).reshape(-1, 3)
    assert (pos[:, 1] > 0.3).all() and np.ptp(pos[:, 1]) < 1e-6  # one plane, behind the robot (camera at -y)
    assert pos[:, 2].min() == pytest.approx(top, abs=1e-5)  # standing on the floor


RAIL_URDF = """<?xml version="1.0"?>
<robot name="railcart">
  <link name="world"/>
  <link name="cart">
    <inertial><origin xyz="0 0 0"/><mass value="1.0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
    <visual><geometry><box size="0.3 0.2 0.2"/></geometry></visual>
  </link>
  <joint name="slider" type="prismatic">
    <parent link="world"/><child link="cart"/>
    <origin xyz="0.1 0 0.3" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="{lower}" upper="{upper}" effort="10.0" velocity="1000.0"/>
  </joint>
  <link name="pole">
    <inertial><origin xyz="0 0 0.5"/><mass value="0.1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0"/></inertial>
    <visual><origin xyz="0 0 0.5"/><geometry><box size="0.04 0.04 1.0"/></geometry></visual>
  </link>
  <joint name="hinge" type="revolute">
    <parent link="cart"/><child link="pole"/><origin xyz="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="0" velocity="1000.0"/>
  </joint>
</robot>
"""


@pytest.mark.parametrize("lower,upper,x_max,expected", [
    (-1.5, 0.7, 0.5, (-1.5, 0.7)),  # finite limits: the rail ends there
    (-100.0, 100.0, 0.5, (-2.0, 2.0)),  # "unbounded" (the paper's carts): the task's +-2 m rail
    (-100.0, 100.0, 3.0, (-2.0, 3.25)),  # ... or the trajectory's range plus 0.25 m
])
def test_rail_spans_the_prismatic_root_joints_limits(tmp_path, lower, upper, x_max, expected):
    import warnings
    urdf = tmp_path / "railcart.urdf"
    urdf.write_text(RAIL_URDF.format(lower=lower, upper=upper))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the limits are not enforced (warned)
        s = load_system(urdf)
    j = _urdf_root_joint(urdf)
    q = np.stack([np.linspace(0, x_max, 21), np.linspace(0, 1, 21)], axis=1)
    scene, _ = replay_scene(s, q, 0.01)
    cmds = [__import__("umsgpack").unpackb(c) for c in scene.recorder.commands()]
    rail = node_commands(cmds, "/meshcat/fixtures/rail0")
    box = rail["set_object"]["object"]["geometries"][0]
    lo, hi = expected
    assert box["width"] == pytest.approx(hi - lo)  # local x runs along the joint's axis
    np.testing.assert_allclose(rail["T"][:3, 0], j["axis"], atol=1e-12)
    np.testing.assert_allclose(rail["T"][:3, 3], j["xyz"] + (lo + hi) / 2 * j["axis"], atol=1e-12)
    for end, x in (("lower", lo), ("upper", hi)):
        np.testing.assert_allclose(node_commands(cmds, f"/meshcat/fixtures/rail0_{end}")["T"][:3, 3],
                                   j["xyz"] + x * j["axis"], atol=1e-12)
    assert not node_commands(cmds, "/meshcat/fixtures/pivot0")  # the hinge rides on the cart


def _non_loopback_ipv4() -> str | None:
    try:
        import psutil
    except ImportError:
        return None
    for addrs in psutil.net_if_addrs().values():
        for a in addrs:
            if a.family == socket.AF_INET and not ipaddress.ip_address(a.address).is_loopback:
                return a.address
    return None


def test_live_server_listens_on_loopback_only(acrobot_scene):
    psutil = pytest.importorskip("psutil")
    with start_server() as server:
        for url in (server.web_url, server.zmq_url):
            assert urlparse(url).hostname == "127.0.0.1", url
        listening = [c for c in psutil.Process(server.pid).net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN]
        ports = {c.laddr.port for c in listening}
        assert server.web_port in ports and urlparse(server.zmq_url).port in ports
        assert all(ipaddress.ip_address(c.laddr.ip).is_loopback for c in listening), listening
        # It serves the viewer on loopback and takes a scene.
        page = urllib.request.urlopen(server.web_url, timeout=10).read().decode()
        assert "main.min.js" in page
        vis = server.visualizer()
        replay_scene(acrobot_scene["system"], acrobot_scene["traj"]["q"][:20], 0.01, visualizer=vis)
        assert "handle_command_bytearray" in vis.static_html()
        if os.path.exists(CHROMIUM):  # the live page (websocket on loopback) shows the robot too
            live = screenshot_url(server.web_url, acrobot_scene["dir"] / "live.png")
            assert robot_pixels(live).sum() > 100
        addr = _non_loopback_ipv4()
        if addr is not None:
            # Control: this address is reachable here when something listens on all interfaces ...
            with socket.socket() as probe:
                probe.bind(("0.0.0.0", 0))
                probe.listen(1)
                socket.create_connection((addr, probe.getsockname()[1]), timeout=3).close()
            # ... but the meshcat server is not listening there.
            with pytest.raises(ConnectionRefusedError):
                socket.create_connection((addr, server.web_port), timeout=3)
    assert server.proc.poll() is not None  # the server is gone after the with-block


def test_cli_html_and_errors(tmp_path, capsys):
    traj = tmp_path / "pend.npz"
    assert main(["simulate", "pendulum", "--steps", "50", "--out", str(traj)]) == 0
    out = tmp_path / "pend.html"
    assert main(["replay", str(traj), "--html", str(out)]) == 0
    assert out.stat().st_size > 500_000 and "MeshCat.Viewer" in out.read_text()
    # one degree of freedom: the pivot is there too, and the overlay gets the task's rewards
    assert node_commands(unpacked(out), "/meshcat/fixtures/pivot0")["set_object"]
    assert '"rewards": [' in out.read_text()
    capsys.readouterr()
    assert main(["replay", str(traj), "--ghosts", "2", "--html", str(out)]) == 2
    assert "--ghosts needs a learned model" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "missing.npz")]) == 2
    assert "no such trajectory file" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    assert main(["replay", str(bad), "--html", str(out)]) == 2
    assert "missing" in capsys.readouterr().err


def test_cli_live_server_mode(tmp_path, capsys):
    psutil = pytest.importorskip("psutil")
    traj = tmp_path / "pend.npz"
    assert main(["simulate", "pendulum", "--steps", "20", "--out", str(traj)]) == 0
    def alive_children():
        return {p.pid for p in psutil.Process().children(recursive=True)
                if p.is_running() and p.status() != psutil.STATUS_ZOMBIE}

    before = alive_children()
    assert main(["replay", str(traj), "--serve-seconds", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "meshcat      http://127.0.0.1:" in out and "listening on 127.0.0.1 only" in out
    assert alive_children() <= before  # the server process it started is gone


def test_cli_help_explains_every_option(capsys):
    with pytest.raises(SystemExit):
        main(["replay", "--help"])
    text = capsys.readouterr().out
    for opt in ("--html", "--ghosts", "--horizon", "--run", "--episode", "--seed", "--steps", "--urdf",
                "--plot", "--open", "--serve-seconds"):
        assert opt in text


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    mbrl = pytest.importorskip("physmbrl.agents.mbrl")
    import torch
    torch.set_num_threads(1)
    d = tmp_path_factory.mktemp("run") / "pendulum"
    cfg = mbrl.MBRLConfig(urdf="pendulum", episodes=1, random_episodes=1, model_batches=50,
                          behaviour_batches=2, episode_length=120, eval_episodes=0)
    mbrl.train(cfg, d, progress=False)
    return d


def test_cli_replays_a_run_with_ghosts_and_plot(tiny_run, tmp_path, capsys):
    out, png = tmp_path / "run.html", tmp_path / "err.png"
    assert main(["replay", str(tiny_run), "--html", str(out), "--horizon", "10", "--plot", str(png),
                 "--steps", "60"]) == 0
    text = capsys.readouterr().out
    assert "3 ghost(s), horizon 10" in text and "deterministic policy" in text
    cmds = scene_commands(out)
    for j in range(3):
        assert any(f"/meshcat/ghost{j}/visuals/".encode() in c for c in cmds)
    assert not any(b"/meshcat/ghost3/" in c for c in cmds)
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["replay", str(tiny_run), "--html", str(out), "--episode", "0", "--ghosts", "1"]) == 0
    assert "stretch 0 of" in capsys.readouterr().out


def test_diverging_ghost_does_not_break_the_scene():
    """A model that blows up (NaN) leaves its ghost at its last finite state; the camera stays on the truth."""
    s = load_system("pendulum")
    task = SwingUpTask(s)
    tr = simulate(s, 30, "sine", 0)

    def exploding(obs, action):
        out = obs * 3.0
        out[np.abs(out) > 50] = np.nan
        return out

    ghosts = imagine_segments(exploding, task, tr["q"], tr["v"], tr["action"], ghost_starts(30, 1, 30))
    assert not np.isfinite(ghosts[0].q).all()
    scene, info = replay_scene(s, tr["q"], tr["dt"], ghosts, 1)
    assert info["ghosts"] == 1
    import umsgpack

    def floats(x):
        if isinstance(x, float):
            yield x
        elif isinstance(x, dict):
            for v in x.values():
                yield from floats(v)
        elif isinstance(x, (list, tuple)):
            for v in x:
                yield from floats(v)

    values = [f for c in scene.recorder.commands() for f in floats(umsgpack.unpackb(c))]
    assert len(values) > 1000 and np.isfinite(values).all()


def test_replay_of_a_urdf_with_package_meshes():
    """example-robot-data's double pendulum: STL meshes behind package:// URIs are embedded."""
    import warnings

    from physmbrl.physics.system import example_robot_data_dir
    try:
        urdf = example_robot_data_dir() / "double_pendulum_description" / "urdf" / "double_pendulum.urdf"
    except FileNotFoundError as err:
        pytest.skip(str(err))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # its position limits are ignored (warned)
        s = load_system(urdf)
    q = np.stack([np.linspace(0, 1, 11), np.zeros(11)], axis=1)
    scene, info = replay_scene(s, q, 0.02)
    cmds = scene.recorder.commands()
    assert info["frames"] == 11
    assert sum(b"_meshfile" in c for c in cmds) >= 3  # base and two links, as mesh data


def _server_children(psutil, parent_pid: int, timeout: float = 120.0) -> list:
    import time
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            kids = [p for p in psutil.Process(parent_pid).children(recursive=True)
                    if "physmbrl.viz.server" in " ".join(p.cmdline())]
        except psutil.NoSuchProcess:
            return []
        if kids:
            return kids
        time.sleep(0.2)
    return []


def _gone(psutil, proc, timeout: float) -> bool:
    try:
        proc.wait(timeout)  # works for a process that is not our child too (polls)
        return True
    except psutil.TimeoutExpired:
        return proc.status() == psutil.STATUS_ZOMBIE


# The portable fallback alone: a parent starting the server as start_server does, with the Linux
# parent-death signal disabled in the child (prctl is given an invalid option and fails).
_WATCHER_ONLY = """
import os, subprocess, sys, time
code = ("import physmbrl.viz.server as s; s.PR_SET_PDEATHSIG = 0; s.main(parent_pid=%d)" % os.getpid())
p = subprocess.Popen([sys.executable, "-u", "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                     stderr=subprocess.DEVNULL, start_new_session=True)
p.stdout.readline(); p.stdout.readline()
print("ready", flush=True)
time.sleep(600)
"""


@pytest.mark.parametrize("how", ["cli", "start_server", "watcher-only"])
def test_live_server_dies_with_its_parent_on_sigkill(tmp_path, how):
    """SIGKILL the process that started the meshcat server (`physmbrl replay` in live mode, a bare
    start_server() caller, or one whose server has only the portable stdin/ppid watcher): the
    server must not outlive it. Real processes; the server is killed in teardown whatever happens."""
    import signal
    import sys
    import time

    psutil = pytest.importorskip("psutil")
    if how == "cli":
        traj = tmp_path / "pend.npz"
        assert main(["simulate", "pendulum", "--steps", "20", "--out", str(traj)]) == 0
        cmd = [sys.executable, "-m", "physmbrl.cli", "replay", str(traj), "--serve-seconds", "600"]
    elif how == "start_server":
        cmd = [sys.executable, "-c", "import time; from physmbrl.viz.server import start_server; "
               "s = start_server(); print('ready', flush=True); time.sleep(600)"]
    else:
        cmd = [sys.executable, "-c", _WATCHER_ONLY]
    parent = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    servers = []
    try:
        for line in parent.stdout:  # wait until the server is up (its URL printed)
            if line.startswith(("meshcat ", "ready")):
                break
        else:
            pytest.fail(f"the parent exited before starting the server (rc {parent.wait()})")
        servers = _server_children(psutil, parent.pid)
        assert len(servers) == 1, "no meshcat server child found"
        server = servers[0]
        assert server.is_running() and server.status() != psutil.STATUS_ZOMBIE
        t0 = time.monotonic()
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(30)
        assert _gone(psutil, server, 10.0), "the meshcat server kept running after its parent was SIGKILLed"
        assert time.monotonic() - t0 < 10.0
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(30)
        for s in servers:
            try:
                s.kill()
            except psutil.NoSuchProcess:
                pass


@pytest.mark.parametrize("kind", ["urdf", "random", "npy", "empty", "npz_without_arrays", "object_arrays",
                                  "damaged_zip", "flat_arrays"])
def test_cli_refuses_what_is_not_a_trajectory_without_mentioning_pickle(tmp_path, capsys, kind):
    """A URDF or random bytes drew numpy's "contains pickled (object) data ... allow_pickle=", which
    is wrong about the file and nudges towards unpickling; now: not a physmbrl trajectory file,
    and what replay accepts."""
    p = tmp_path / {"urdf": "robot.urdf", "random": "junk.bin", "npy": "a.npy"}.get(kind, f"{kind}.npz")
    if kind == "urdf":
        p.write_text((Path(__file__).resolve().parents[2] / "urdf" / "acrobot.urdf").read_text())
    elif kind == "random":
        p.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "npy":
        np.save(p, np.zeros(3))
    elif kind == "empty":
        p.write_bytes(b"")
    elif kind == "npz_without_arrays":
        np.savez(p, x=np.zeros(3))
    elif kind == "object_arrays":
        np.savez(p, q=np.array([{}], dtype=object), v=0, action=0, dt=0.01, urdf="pendulum")
    elif kind == "damaged_zip":
        p.write_bytes(b"PK\x03\x04" + b"x" * 200)
    else:
        np.savez(p, q=np.zeros(3), v=np.zeros(3), action=np.zeros(2), dt=0.01, urdf="pendulum")
    capsys.readouterr()
    assert main(["replay", str(p), "--html", str(tmp_path / "out.html")]) == 2
    lines = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"physmbrl replay: error: {p} is not a physmbrl trajectory file (")
    assert lines[0].endswith("replay accepts a trajectory .npz written by `physmbrl simulate --out`, or a run "
                             "directory (or its checkpoint.pt) of `physmbrl train`")
    assert "allow_pickle" not in lines[0] and "pickle.load" not in lines[0]
    assert not (tmp_path / "out.html").exists()


def test_cli_unwritable_html_refused_before_building_the_scene(tmp_path, capsys):
    traj = tmp_path / "pend.npz"
    assert main(["simulate", "pendulum", "--steps", "5", "--out", str(traj)]) == 0
    capsys.readouterr()
    assert main(["replay", str(traj), "--html", "/etc/hostname/x.html"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err == "physmbrl replay: error: --html /etc/hostname/x.html: /etc/hostname is a file, not a directory\n"
