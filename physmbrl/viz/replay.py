"""Meshcat replay of a true trajectory and of imagined (learned-model) rollouts beside it.

A :class:`ReplayScene` puts the robot of a :class:`~physmbrl.system.System` into a meshcat
scene through Pinocchio's ``MeshcatVisualizer`` (URDF geometry and colours), adds
translucent *ghost* copies for imagined rollouts, and plays everything as one meshcat
animation.  The scene goes either

- to a live meshcat server (:func:`physmbrl.viz.server.start_server`, loopback only), or
- into one self-contained HTML file (:meth:`ReplayScene.html`): meshcat's JavaScript bundle
  is inlined and the scene is replayed from embedded commands, so the file opens in a
  browser without any server or network.

Camera: looking along the normal of the plane of motion (for the paper's systems, whose
revolute joints turn about +y, along +y with x to the right and z up), framed on the
space the trajectory sweeps, with a narrow field of view so that the side view is nearly
orthographic.  The grid (edge-on in this view) and axes are hidden; the background is light.

Ghosts: the imagined segments, their schedule (ghost ``j`` of ``N`` re-anchored on the true
state every ``horizon`` steps, staggered) and their errors come from
:mod:`physmbrl.viz.ghosts`; this module only plays them (a diverged ghost stays at its last
finite state).  Those names are still importable from here, the old import path, kept for
one release.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

# the old import path of the ghost rollouts (moved to physmbrl.viz.ghosts); GhostRollout is used below
from .ghosts import (GhostRollout, ghost_starts, imagine_segments, rollout_errors,  # noqa: F401
                     simulator_step_fn, torch_step_fn)

# Ghost colours: translucent violets (a hue absent from the URDFs' orange/blue/green/grey).
GHOST_RGBA = ((0.55, 0.25, 0.95, 0.35), (0.80, 0.30, 0.85, 0.35), (0.40, 0.35, 0.75, 0.35),
              (0.65, 0.45, 1.00, 0.35))
PAGE_BACKGROUND = "#f4f5f7"
FOV_DEG = 30.0
MAX_FPS = 50.0
MIN_EXTENT = 0.15  # m, half-size of the framed region at least
REPETITIONS = 1000  # the animation loops (meshcat needs a finite count)


# ---------------------------------------------------------------------------------------
# A meshcat "window" that records commands instead of sending them to a server.
# ---------------------------------------------------------------------------------------
class RecordingWindow:
    """Stands in for ``meshcat.visualizer.ViewerWindow``: keeps the scene tree in memory.

    It mirrors what meshcat's server keeps (``meshcat.servers.zmqserver``), so
    :meth:`static_html` gives the same scene as ``Visualizer.static_html()`` without a
    server, and with commands applied synchronously in order.
    """

    web_url = None

    def __init__(self):
        from meshcat.servers.tree import SceneTree
        self.tree = SceneTree()

    def send(self, command) -> None:
        import umsgpack
        from meshcat.servers.tree import SceneTree, find_node

        data = command.lower()
        packed = umsgpack.packb(data)
        path = [p for p in data["path"].split("/") if p]
        kind = data["type"]
        node = find_node(self.tree, path)
        if kind == "set_object":
            node.object = packed
            node.properties = []
        elif kind == "set_transform":
            node.transform = packed
        elif kind == "set_property":
            node.properties.append(packed)
        elif kind == "set_animation":
            node.animation = packed
        elif kind == "delete":
            if path:
                parent = find_node(self.tree, path[:-1])
                parent.pop(path[-1], None)
            else:
                self.tree = SceneTree()

    def commands(self) -> list[bytes]:
        from meshcat.servers.tree import walk
        out: list[bytes] = []
        anims: list[bytes] = []
        for node in walk(self.tree):
            if node.object is not None:
                out.append(node.object)
            out.extend(node.properties)
            if node.transform is not None:
                out.append(node.transform)
            if node.animation is not None:
                anims.append(node.animation)
        return out + anims  # animations last, once every object they move exists

    def static_html(self, title: str = "physmbrl replay", caption: str = "") -> str:
        import importlib.resources as ir
        js = (ir.files("meshcat") / "viewer" / "dist" / "main.min.js").read_text(encoding="utf-8")
        cmds = ",\n".join(f'"{base64.b64encode(c).decode("ascii")}"' for c in self.commands())
        js_safe = js.replace("</script", "<\\/script")
        cap = (f'<div id="physmbrl-caption">{_escape(caption)}</div>' if caption else "")
        return f"""<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>{_escape(title)}</title>
<style>
  body {{ margin: 0; background: {PAGE_BACKGROUND}; }}
  #meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}
  #physmbrl-caption {{ position: absolute; left: 8px; top: 6px; font: 13px sans-serif;
                      color: #222; background: rgba(255,255,255,0.7); padding: 2px 6px; }}
</style></head>
<body>
<div id="meshcat-pane"></div>
{cap}
<script>
{js_safe}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
var physmbrl_commands = [
{cmds}
];
for (var i = 0; i < physmbrl_commands.length; i++) {{
  var s = atob(physmbrl_commands[i]);
  var b = new Uint8Array(s.length);
  for (var k = 0; k < s.length; k++) b[k] = s.charCodeAt(k);
  viewer.handle_command_bytearray(b);
}}
document.title = document.title + " (loaded)";
</script>
</body>
</html>
"""


def _escape(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


# ---------------------------------------------------------------------------------------
# The scene
# ---------------------------------------------------------------------------------------
def load_visual_model(system):
    """The URDF's visual geometry; ``package://`` meshes are looked up in the URDF's ancestors."""
    from ..errors import URDFError
    path = system.path.resolve()
    dirs = [str(d) for d in path.parents]
    from ..system import urdfdom_messages

    with urdfdom_messages() as said:  # urdfdom's C++ text was reported (once, in one line) at load
        try:
            return pin.buildGeomFromUrdf(system.model, str(path), pin.GeometryType.VISUAL, package_dirs=dirs)
        except Exception as err:  # noqa: BLE001 - Pinocchio raises ValueError/RuntimeError with C++ text
            error = err
    raise URDFError(f"cannot load the visual geometry of {system.path} for the viewer: "
                    f"{said[0] or error}") from None


@dataclass
class _Robot:
    viz: object
    data: object
    gdata: object
    names: list = field(default_factory=list)  # (geometry id, viewer node name) of moving parts


class ReplayScene:
    """A meshcat scene for one system: camera, background, robots, animation.

    Parameters
    ----------
    system : the :class:`~physmbrl.system.System`.
    visualizer : a ``meshcat.Visualizer`` (e.g. ``MeshcatServer.visualizer()``); by default
        an in-memory one whose scene :meth:`html` writes out.
    """

    def __init__(self, system, visualizer=None):
        import meshcat

        self.system = system
        self.recorder = None
        if visualizer is None:
            self.recorder = RecordingWindow()
            visualizer = meshcat.Visualizer(window=self.recorder)
        self.vis = visualizer
        self.visual_model = load_visual_model(system)
        self.robots: dict[str, _Robot] = {}
        self.caption = ""
        # meshcat 0.3's gradient background renders black-to-brown in current browsers
        # (an RGB data texture read as RGBA); without it the page's light colour shows.
        self.vis["/Background"].set_property("visible", False)
        self.vis["/Grid"].set_property("visible", False)
        self.vis["/Axes"].set_property("visible", False)
        self.frame(None)

    # -- camera ---------------------------------------------------------------------
    def view_axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(towards camera, image right, image up) in world coordinates.

        The camera looks along the common axis of the revolute joints (the normal of the
        plane of motion), from the side where the image's right is +x, or +y for motion
        in the horizontal plane.
        """
        s = self.system
        data = s.model.createData()
        pin.forwardKinematics(s.model, data, s.to_pinocchio(np.zeros(s.n)))
        axes = []
        for j in s.revolute_idx:
            jid = int(j) + 1
            kind = s.model.joints[jid].shortname()
            local = {"X": 0, "Y": 1, "Z": 2}.get(kind[-1]) if kind[-2:-1] in ("R", "B") else None
            R = data.oMi[jid].rotation
            if local is not None:
                axes.append(R[:, local])
        n = np.array([0.0, 1.0, 0.0])
        if axes:
            a = np.array(axes)
            a = a * np.sign(a @ a[0])[:, None]
            n = a.mean(0)
            n /= np.linalg.norm(n)
        if abs(n[2]) > 0.9:  # motion in the horizontal plane: look down
            d = np.array([0.0, -1e-3, 1.0])
            up_world = np.array([0.0, 1.0, 0.0])
        else:
            d = n if n @ np.array([0.3, -1.0, 0.0]) > 0 else -n
            up_world = np.array([0.0, 0.0, 1.0])
        d /= np.linalg.norm(d)
        right = np.cross(-d, up_world)
        right /= np.linalg.norm(right)
        up = np.cross(right, -d)
        return d, right, up

    def frame(self, points: np.ndarray | None) -> None:
        """Point the camera at the box around ``points`` (k, 3) (None: a 2 m square at the origin)."""
        d, right, up = self.view_axes()
        if points is None or len(points) == 0:
            points = np.array([[-1.0, 0, -1.0], [1.0, 0, 1.0]])
        px, py = points @ right, points @ up
        cx, cy = (px.max() + px.min()) / 2, (py.max() + py.min()) / 2
        hw = max((px.max() - px.min()) / 2, MIN_EXTENT) + 0.15
        hh = max((py.max() - py.min()) / 2, MIN_EXTENT) + 0.15
        depth = float(np.ptp(points @ d)) / 2 if len(points) > 1 else 0.0
        half = max(hh, hw / 1.2)  # fits a window at least 1.2 times wider than tall
        dist = half / math.tan(math.radians(FOV_DEG / 2)) + depth
        target = cx * right + cy * up + float(np.mean(points @ d)) * d
        # meshcat's orbit controls always turn about the world origin, so the scene (all
        # robots live under /meshcat) is shifted to put the target there.
        T = np.eye(4)
        T[:3, 3] = -target
        self.vis.set_transform(T)
        self.vis["/Cameras/default"].set_transform(np.eye(4))
        cam = self.vis["/Cameras/default/rotated/<object>"]
        # The camera's parent is rotated +90 deg about x: local (a, b, c) is world (a, -c, b).
        off = dist * d
        cam.set_property("position", [float(off[0]), float(off[2]), float(-off[1])])
        cam.set_property("fov", FOV_DEG)
        cam.set_property("near", max(0.01, dist / 1000))
        cam.set_property("far", dist * 10 + 10)

    # -- robots -----------------------------------------------------------------------
    def add_robot(self, name: str, rgba=None, static: bool = True) -> None:
        """Load the system's visual geometry under ``/meshcat/<name>``.

        ``rgba`` overrides the URDF colours (alpha < 1 is translucent); ``static=False``
        leaves out geometry fixed to the world (e.g. a cart's rail), which ghosts share.
        """
        from pinocchio.visualize import MeshcatVisualizer

        gm = self.visual_model
        if not static:
            gm = pin.GeometryModel()
            for go in self.visual_model.geometryObjects:
                if go.parentJoint != 0:
                    gm.addGeometryObject(go)
        viz = MeshcatVisualizer(self.system.model, None, gm)
        viz.initViewer(viewer=self.vis)
        viz.loadViewerModel(rootNodeName=name, visual_color=None if rgba is None else list(rgba))
        names = [(i, viz.getViewerNodeName(go, pin.GeometryType.VISUAL))
                 for i, go in enumerate(gm.geometryObjects)]
        self.robots[name] = _Robot(viz, viz.data, viz.visual_data, names)

    def _placements(self, name: str, q: np.ndarray) -> list[tuple[str, np.ndarray]]:
        r = self.robots[name]
        viz = r.viz
        pin.forwardKinematics(self.system.model, r.data, self.system.to_pinocchio(np.asarray(q, float)))
        pin.updateGeometryPlacements(self.system.model, r.data, viz.visual_model, r.gdata)
        out = []
        for gid, node in r.names:
            T = r.gdata.oMg[gid].homogeneous.copy()
            T[:3, :3] = T[:3, :3] @ np.diag(viz.visual_model.geometryObjects[gid].meshScale)
            out.append((node, T))
        return out

    def show(self, name: str, q) -> None:
        """Place robot ``name`` at configuration ``q`` (minimal coordinates)."""
        for node, T in self._placements(name, q):
            self.vis[node].set_transform(T)

    def set_visible(self, name: str, visible: bool) -> None:
        self.vis[name].set_property("visible", bool(visible))

    def swept_points(self, qs: np.ndarray, name: str | None = None) -> np.ndarray:
        """Corner points of every geometry of robot ``name`` over configurations ``qs``."""
        name = name or next(iter(self.robots))
        r = self.robots[name]
        corners = {}
        for gid, _ in r.names:  # each geometry's local bounding box (boxes, spheres, meshes)
            go = r.viz.visual_model.geometryObjects[gid]
            try:
                go.geometry.computeLocalAABB()
                lo, hi = go.geometry.aabb_local.min_ * go.meshScale, go.geometry.aabb_local.max_ * go.meshScale
                corners[gid] = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                         for z in (lo[2], hi[2])])
            except Exception:  # noqa: BLE001 - a geometry without a bounding box: its origin
                corners[gid] = np.zeros((1, 3))
        pts = []
        step = max(1, len(qs) // 200)
        for q in qs[::step]:
            for (gid, _), (_, T) in zip(r.names, self._placements(name, q)):
                R = T[:3, :3] / np.where(r.viz.visual_model.geometryObjects[gid].meshScale == 0, 1,
                                         r.viz.visual_model.geometryObjects[gid].meshScale)
                pts.append(corners[gid] @ R.T + T[:3, 3])
        return np.vstack(pts)

    # -- animation --------------------------------------------------------------------
    def animate(self, q: np.ndarray, dt: float, ghosts: list[GhostRollout] = (), n_ghosts: int | None = None,
                true_name: str = "robot", max_fps: float = MAX_FPS, frame_camera: bool = True) -> dict:
        """Add the true robot (``q`` (T+1, n)) and ghosts, and play them as one animation.

        Returns a summary: frames, fps, duration [s], ghosts.
        """
        from meshcat.animation import Animation

        q = np.asarray(q, float)
        n_ghosts = (max((g.ghost for g in ghosts), default=-1) + 1) if n_ghosts is None else n_ghosts
        if true_name not in self.robots:
            self.add_robot(true_name)
        for j in range(n_ghosts):
            if f"ghost{j}" not in self.robots:
                self.add_robot(f"ghost{j}", GHOST_RGBA[j % len(GHOST_RGBA)], static=False)
        stride = max(1, int(math.ceil(1.0 / (dt * max_fps) - 1e-9)))
        fps = 1.0 / (dt * stride)
        ks = np.arange(0, len(q), stride)
        # Ghost state at every true step k: the segment of that ghost covering k.
        ghost_q = np.repeat(q[None], n_ghosts, 0) if n_ghosts else np.zeros((0,) + q.shape)
        for g in ghosts:
            L = min(len(g.q), len(q) - g.start)
            gq = np.array(g.q[:L], dtype=float)
            for h in range(1, L):  # a diverged imagination stays at its last finite state
                if not np.isfinite(gq[h]).all():
                    gq[h] = gq[h - 1]
            ghost_q[g.ghost, g.start:g.start + L] = gq
        anim = Animation(default_framerate=fps)
        for f, k in enumerate(ks):
            with anim.at_frame(self.vis, f) as frame:
                for node, T in self._placements(true_name, q[k]):
                    frame[node].set_transform(T)
                for j in range(n_ghosts):
                    for node, T in self._placements(f"ghost{j}", ghost_q[j, k]):
                        frame[node].set_transform(T)
        # The still scene (before the animation starts, or without JavaScript animation).
        self.show(true_name, q[0])
        for j in range(n_ghosts):
            self.show(f"ghost{j}", ghost_q[j, 0])
        if frame_camera:  # on the true motion only: a drifting ghost may leave the picture
            self.frame(self.swept_points(q, true_name))
        self.vis.set_animation(anim, play=True, repetitions=REPETITIONS)
        return {"frames": len(ks), "fps": fps, "duration": len(ks) / fps, "ghosts": n_ghosts}

    def html(self) -> str:
        """The scene as one self-contained HTML page (only for the in-memory visualizer)."""
        if self.recorder is None:
            return self.vis.static_html()
        return self.recorder.static_html(title=f"physmbrl replay: {self.system.name}", caption=self.caption)

    def save_html(self, path) -> None:
        from pathlib import Path
        Path(path).write_text(self.html(), encoding="utf-8")

    def ipython_html(self, height: int = 400):
        """An ``IPython.display.HTML`` that embeds the scene (an iframe with ``srcdoc``)."""
        import warnings

        from IPython.display import HTML
        doc = self.html().replace("&", "&amp;").replace('"', "&quot;")
        with warnings.catch_warnings():  # IPython suggests IFrame, which cannot embed a srcdoc
            warnings.simplefilter("ignore", UserWarning)
            return HTML(f'<iframe srcdoc="{doc}" style="width:100%;height:{height}px;border:none"></iframe>')


def replay_scene(system, q, dt, ghosts=(), n_ghosts=None, visualizer=None, caption: str = "") -> tuple[ReplayScene, dict]:
    """Build a scene with the true trajectory and ghosts, animated; returns (scene, summary)."""
    scene = ReplayScene(system, visualizer)
    scene.caption = caption
    info = scene.animate(q, dt, list(ghosts), n_ghosts)
    return scene, info