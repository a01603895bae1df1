"""Meshcat replay of a true trajectory and of imagined (learned-model) rollouts beside it.

A :class:`ReplayScene` puts the robot of a :class:`~physmbrl.physics.system.System` into a meshcat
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
orthographic.  meshcat's own grid (edge-on in this view) and axes are hidden; the background
is light.

Fixtures (:meth:`ReplayScene.add_fixtures`, static, under ``/meshcat/fixtures``): a dark pivot
disc on the axis of each revolute joint fixed to the world, a dark rail with end stops along
each prismatic joint fixed to the world (over its position limits, or where they are the
"unbounded" +-100 m, over the task's +-2 m rail and the trajectory's range), a grey floor
line (on a light ground) below the lowest point the true robot reaches, and a light 0.5 m grid on a plane behind
the robot (for motion in the horizontal plane: the grid below it, no floor).

What each output shows: the HTML file (:meth:`ReplayScene.html`) adds an overlay (HTML
over the canvas, updated every animation frame from meshcat's animation clock): time, step
``k/N``, the reward of the state reached at step ``k`` and the return so far (when rewards are
given), and a legend of the true robot (its URDF colours) and the imagined ghosts
(translucent violet).  The live server shows meshcat's stock page: the same scene and
fixtures, with the animation time in meshcat's "Animations" control panel, but no overlay.

Ghosts: the imagined segments, their schedule (ghost ``j`` of ``N`` re-anchored on the true
state every ``horizon`` steps, staggered) and their errors come from
:mod:`physmbrl.viz.ghosts`; this module only plays them (a diverged ghost stays at its last
finite state).
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from .ghosts import GhostRollout

# Ghost colours: translucent violets (a hue absent from the URDFs' orange/blue/green/grey).
GHOST_RGBA = ((0.55, 0.25, 0.95, 0.35), (0.80, 0.30, 0.85, 0.35), (0.40, 0.35, 0.75, 0.35),
              (0.65, 0.45, 1.00, 0.35))
PAGE_BACKGROUND = "#f4f5f7"
FOV_DEG = 30.0
MAX_FPS = 50.0
MIN_EXTENT = 0.15  # m, half-size of the framed region at least
# Fixtures (unlit colours, so they read the same at any angle).
PIVOT_RGB = 0x26282c
RAIL_RGB = 0x3a3d42
FLOOR_RGB = 0x8e939b
GROUND_RGB = 0xe2e4e8
GRID_RGB = 0xd3d6db
PIVOT_RADIUS = 0.05  # m (the bundled links are 0.04 m thick)
RAIL_THICKNESS = 0.02  # m
RAIL_MARGIN = 0.25  # m beyond the trajectory's range, for a rail without finite limits
FLOOR_GAP = 0.08  # m between the lowest point the robot reaches and the floor's top
FLOOR_THICKNESS = 0.03  # m
GRID_STEP = 0.5  # m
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

    def static_html(self, title: str = "physmbrl replay", caption: str = "", overlay: str = "") -> str:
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
{OVERLAY_CSS}
</style></head>
<body>
<div id="meshcat-pane"></div>
{cap}
{overlay}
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
{OVERLAY_JS if overlay else ""}
</body>
</html>
"""


# The HTML overlay: an info line (bottom left) and a legend (top right) over the canvas.
OVERLAY_CSS = """
  .physmbrl-box { position: absolute; font: 14px/1.35 sans-serif; color: #1d1f23;
                  background: rgba(255,255,255,0.88); border: 1px solid #c4c8cf; padding: 4px 8px; }
  #physmbrl-info { left: 8px; top: 32px; font-family: monospace; font-size: 15px; white-space: pre; }
  #physmbrl-legend { right: 8px; bottom: 8px; }
  .physmbrl-swatch { display: inline-block; width: 12px; height: 12px; margin-right: 1px;
                     vertical-align: -1px; border: 1px solid rgba(0,0,0,0.25); }
  .physmbrl-row { white-space: nowrap; }
"""

# Reads meshcat's animation clock (viewer.animator.time: the clip time in seconds, looping).
OVERLAY_JS = """<script>
(function () {
  var tl = JSON.parse(document.getElementById("physmbrl-timeline").textContent);
  var el = document.getElementById("physmbrl-info");
  function pad(s, n) { s = String(s); while (s.length < n) s = " " + s; return s; }
  function show() {
    var t = (viewer.animator && viewer.animator.time) || 0;
    var f = Math.max(0, Math.min(tl.frames - 1, Math.round(t * tl.fps)));
    var k = f * tl.stride;
    var text = "t " + (k * tl.dt).toFixed(2) + " s   step " + pad(k, String(tl.steps).length) + " / " + tl.steps;
    if (tl.rewards) {
      text += "   reward " + (k > 0 ? tl.rewards[k - 1].toFixed(3) : "  -  ");
      text += "   return " + (k > 0 ? tl.returns[k - 1] : 0).toFixed(2);
    }
    el.textContent = text;
    el.setAttribute("data-step", String(k));
    requestAnimationFrame(show);
  }
  show();
})();
</script>"""


def _css_rgba(c) -> str:
    r, g, b = (int(round(255 * float(x))) for x in c[:3])
    a = float(c[3]) if len(c) > 3 else 1.0
    return f"rgba({r},{g},{b},{a:.2f})"


def _overlay(tl: dict) -> str:
    """The overlay's HTML: the timeline as JSON, the info line, the legend."""
    import json
    rewards = tl.get("rewards")
    data = {"fps": tl["fps"], "stride": tl["stride"], "dt": tl["dt"], "frames": tl["frames"], "steps": tl["steps"],
            "rewards": None, "returns": None}
    if rewards is not None:
        data["rewards"] = [round(float(x), 6) for x in rewards]
        data["returns"] = [round(float(x), 6) for x in np.cumsum(rewards)]
    true_sw = "".join(f'<span class="physmbrl-swatch" style="background:{_css_rgba(c)}"></span>'
                      for c in tl.get("colours", [])[:4])
    rows = [f'<div class="physmbrl-row">{true_sw} true (simulator)</div>']
    if tl.get("ghosts"):
        ghost_sw = "".join(f'<span class="physmbrl-swatch" style="background:{_css_rgba(c)}"></span>'
                           for c in GHOST_RGBA[:min(tl["ghosts"], len(GHOST_RGBA))])
        rows.append(f'<div class="physmbrl-row">{ghost_sw} imagined (learned model)</div>')
    return (f'<script type="application/json" id="physmbrl-timeline">{json.dumps(data)}</script>\n'
            f'<div id="physmbrl-info" class="physmbrl-box">t 0.00 s   step 0 / {tl["steps"]}</div>\n'
            f'<div id="physmbrl-legend" class="physmbrl-box">{"".join(rows)}</div>')


def _placement(p, axis, column: int) -> np.ndarray:
    """A 4x4 transform at ``p`` whose local axis ``column`` (0 x, 1 y, 2 z) is ``axis``."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    b = np.cross(helper, a)
    b /= np.linalg.norm(b)
    c = np.cross(a, b)
    cols = [None, None, None]
    cols[column], cols[(column + 1) % 3], cols[(column + 2) % 3] = a, b, c
    T = np.eye(4)
    T[:3, :3] = np.column_stack(cols)
    T[:3, 3] = p
    return T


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
    from ..physics.system import urdfdom_messages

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
    system : the :class:`~physmbrl.physics.system.System`.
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
        # fits a window at least 1.2 times wider than tall, with the top and bottom eighths
        # free for the HTML overlay (info line, legend)
        half = max(hh / 0.75, hw / 1.2)
        dist = half / math.tan(math.radians(FOV_DEG / 2)) + depth
        target = cx * right + cy * up + float(np.mean(points @ d)) * d
        self.view = {"target": target, "half_width": half * 1.2 * 1.6, "half_height": half * 1.6,
                     "depth": depth, "distance": dist}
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

    # -- fixtures ---------------------------------------------------------------------
    def root_joints(self) -> list[dict]:
        """The joints fixed to the world: kind, world position and axis at q = 0, limits."""
        s = self.system
        data = s.model.createData()
        q0 = s.to_pinocchio(np.zeros(s.n))
        pin.computeJointJacobians(s.model, data, q0)
        out = []
        for i, jt in enumerate(s.joints):
            if jt.parent != -1:
                continue
            jid = i + 1  # one Pinocchio joint per degree of freedom, in order
            J = np.asarray(pin.getJointJacobian(s.model, data, jid, pin.ReferenceFrame.LOCAL))
            J = J.reshape(6, -1)[:, jt.idx_v]  # (6,) for a model with one degree of freedom
            local = J[3:] if jt.kind == "revolute" else J[:3]
            R = data.oMi[jid].rotation
            axis = R @ local / np.linalg.norm(local)
            out.append({"index": i, "name": jt.name, "kind": jt.kind, "position": data.oMi[jid].translation.copy(),
                        "axis": axis, "lower": float(s.model.lowerPositionLimit[jt.idx_q]),
                        "upper": float(s.model.upperPositionLimit[jt.idx_q])})
        return out

    def rail_span(self, joint: dict, q: np.ndarray) -> tuple[float, float]:
        """(lower, upper) joint positions a prismatic root joint's rail spans.

        A finite limit inside +-UNBOUNDED_RAIL is the rail's end; the paper's carts have
        +-100 m there (meaning "unbounded"), so such an end is the task's rail end
        (``SwingUpTask.cart_limit``) or the trajectory's range plus a margin, whichever is
        farther.
        """
        from ..physics.system import UNBOUNDED_RAIL
        from ..tasks import SwingUpTask

        x = np.asarray(q, float)[:, joint["index"]] if len(q) else np.zeros(1)
        lo, hi = joint["lower"], joint["upper"]
        if not (math.isfinite(lo) and lo > -UNBOUNDED_RAIL):
            lo = min(float(x.min()) - RAIL_MARGIN, -SwingUpTask.cart_limit)
        if not (math.isfinite(hi) and hi < UNBOUNDED_RAIL):
            hi = max(float(x.max()) + RAIL_MARGIN, SwingUpTask.cart_limit)
        return lo, hi

    def add_fixtures(self, q: np.ndarray, swept: np.ndarray | None = None, frame_camera: bool = True) -> dict:
        """Pivots, rails, floor and grid (static, under ``/meshcat/fixtures``) for trajectory ``q``.

        ``swept``: points the true robot reaches (default: from ``q``); the floor goes below
        them and, with ``frame_camera``, the camera frames them and the rails.  Returns what
        was placed: pivots (position, axis), rails (start, end), floor height, grid lines.
        """
        import meshcat.geometry as g

        q = np.asarray(q, float)
        if swept is None:
            swept = self.swept_points(q) if self.robots else np.zeros((1, 3))
        d, right, up = self.view_axes()
        roots = self.root_joints()
        pivots = [(r["position"], r["axis"]) for r in roots if r["kind"] == "revolute"]
        rails = []
        for r in roots:
            if r["kind"] == "prismatic":
                lo, hi = self.rail_span(r, q)
                rails.append((r["position"] + lo * r["axis"], r["position"] + hi * r["axis"], r["axis"]))
        ends = [p for a, b, _ in rails for p in (a, b)] + [p for p, _ in pivots]
        if frame_camera:
            self.frame(np.vstack([swept, *ends]) if ends else swept)
        fx = self.vis["fixtures"]
        fx.delete()
        dark = g.MeshBasicMaterial(color=PIVOT_RGB)
        for i, (p, a) in enumerate(pivots):  # a disc on the axis, in front of the links (+-0.02 m)
            node = fx[f"pivot{i}"]
            node.set_object(g.Cylinder(0.12, PIVOT_RADIUS), dark)  # meshcat's cylinder runs along y
            node.set_transform(_placement(p, a, column=1))
        rail_mat = g.MeshBasicMaterial(color=RAIL_RGB)
        for i, (a, b, ax) in enumerate(rails):
            length = float(np.linalg.norm(b - a))
            node = fx[f"rail{i}"]
            node.set_object(g.Box([length, RAIL_THICKNESS, RAIL_THICKNESS]), rail_mat)
            node.set_transform(_placement((a + b) / 2, ax, column=0))
            for end, p in (("lower", a), ("upper", b)):  # end stops, taller than the rail
                stop = fx[f"rail{i}_{end}"]
                stop.set_object(g.Box([RAIL_THICKNESS * 1.5, 0.08, 0.14]), rail_mat)
                stop.set_transform(_placement(p, ax, column=0))
        view = getattr(self, "view", None) or {"target": np.zeros(3), "half_height": 1.0, "depth": 0.0}
        target, half = view["target"], max(view["half_height"], 0.5)
        side = abs(up[2]) > 0.5  # the usual side view: z is up in the picture
        pts = np.vstack([swept, *ends]) if ends else swept
        floor = None
        cu, cw = float(target @ right), float(target @ up)
        span = 3.0 * half
        if side:
            floor = float((pts @ up).min()) - FLOOR_GAP  # the floor's top
            centre = (cu * right + (floor - FLOOR_THICKNESS / 2) * up + float(target @ d) * d)
            node = fx["floor"]
            node.set_object(g.Box([2 * span, 0.6, FLOOR_THICKNESS]), g.MeshBasicMaterial(color=FLOOR_RGB))
            T = np.eye(4)
            T[:3, :3] = np.column_stack([right, -d, up])
            T[:3, 3] = centre
            node.set_transform(T)
            ground = fx["ground"]  # a light body under the floor line, so that "below" reads as ground
            depth_below = 4.0 * half
            ground.set_object(g.Box([2 * span, 0.6, depth_below]), g.MeshBasicMaterial(color=GROUND_RGB))
            T = T.copy()
            T[:3, 3] = centre - (FLOOR_THICKNESS / 2 + depth_below / 2) * up
            ground.set_transform(T)
        # The grid: lines every GRID_STEP on a plane behind the robot (above the floor).
        behind = float(target @ d) - view.get("depth", 0.0) - 0.35
        w0 = floor if floor is not None else cw - span
        us = np.arange(math.ceil((cu - span) / GRID_STEP), math.floor((cu + span) / GRID_STEP) + 1) * GRID_STEP
        ws = np.arange(math.ceil(w0 / GRID_STEP), math.floor((cw + span) / GRID_STEP) + 1) * GRID_STEP
        segs = []
        for u in us:
            segs += [(u, w0), (u, cw + span)]
        for w in ws:
            segs += [(cu - span, w), (cu + span, w)]
        if segs:
            uw = np.array(segs)
            xyz = uw[:, :1] * right + uw[:, 1:] * up + behind * d
            fx["grid"].set_object(g.LineSegments(g.PointsGeometry(xyz.T.astype(np.float32)),
                                                 g.LineBasicMaterial(color=GRID_RGB)))
        self.fixtures = {"pivots": pivots, "rails": [(a, b) for a, b, _ in rails], "floor": floor,
                         "grid_lines": len(segs) // 2}
        return self.fixtures

    # -- animation --------------------------------------------------------------------
    def animate(self, q: np.ndarray, dt: float, ghosts: list[GhostRollout] = (), n_ghosts: int | None = None,
                true_name: str = "robot", max_fps: float = MAX_FPS, frame_camera: bool = True,
                rewards=None, fixtures: bool = True) -> dict:
        """Add the true robot (``q`` (T+1, n)), ghosts and fixtures, and play them as one animation.

        ``rewards`` (T,): the reward of the state reached at each step 1..T, shown (with the
        return so far) in the HTML overlay.  Returns a summary: frames, fps, duration [s], ghosts.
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
        # the camera is on the true motion (and rails) only: a drifting ghost may leave the picture
        swept = self.swept_points(q, true_name)
        if fixtures:
            self.add_fixtures(q, swept, frame_camera)
        elif frame_camera:
            self.frame(swept)
        if rewards is not None:
            rewards = np.asarray(rewards, float).reshape(-1)
            if len(rewards) != len(q) - 1:
                raise ValueError(f"rewards has {len(rewards)} entries for {len(q) - 1} steps")
        self.timeline = {"fps": fps, "stride": stride, "dt": float(dt), "frames": len(ks), "steps": len(q) - 1,
                         "rewards": rewards, "ghosts": n_ghosts,
                         "colours": self.link_colours(true_name)}
        self.vis.set_animation(anim, play=True, repetitions=REPETITIONS)
        return {"frames": len(ks), "fps": fps, "duration": len(ks) / fps, "ghosts": n_ghosts}

    def link_colours(self, name: str = "robot") -> list[tuple]:
        """The distinct URDF colours (RGBA) of robot ``name``'s moving geometry, for the legend."""
        if name not in self.robots:
            return []
        gm = self.robots[name].viz.visual_model
        out = []
        for gid, _ in self.robots[name].names:
            go = gm.geometryObjects[gid]
            c = tuple(round(float(x), 3) for x in go.meshColor)
            if go.parentJoint != 0 and c not in out:
                out.append(c)
        return out

    def overlay_html(self) -> str:
        """The HTML overlay (info line and legend) of the last :meth:`animate`; '' before it."""
        tl = getattr(self, "timeline", None)
        if tl is None:
            return ""
        return _overlay(tl)

    def html(self) -> str:
        """The scene as one self-contained HTML page (only for the in-memory visualizer)."""
        if self.recorder is None:
            return self.vis.static_html()
        return self.recorder.static_html(title=f"physmbrl replay: {self.system.name}", caption=self.caption,
                                         overlay=self.overlay_html())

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


def replay_scene(system, q, dt, ghosts=(), n_ghosts=None, visualizer=None, caption: str = "",
                 rewards=None) -> tuple[ReplayScene, dict]:
    """Build a scene with the true trajectory, ghosts and fixtures, animated; returns (scene, summary).

    ``rewards`` (T,): reward of the state reached at each step, for the HTML overlay."""
    scene = ReplayScene(system, visualizer)
    scene.caption = caption
    info = scene.animate(q, dt, list(ghosts), n_ghosts, rewards=rewards)
    return scene, info