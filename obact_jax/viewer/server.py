"""``obact view RUN_DIR``: a browser viewer of stored active-vision runs (viser, the optional ``viewer``
extra).

It serves every viewer folder (``viewer.data``) at or below RUN_DIR, one at a time (a dropdown picks it):
the fitted Gaussians as a splat scene placed by the fit's alignment, each camera as a frustum (exploration
views blue for the observer and orange for the actor, candidates by match score on a dark-to-bright ramp
and grey where infeasible, the initial view yellow, the refined view magenta, the reached view green, the
located demonstration camera red, v*_demo by truth dark red), the robot's links at its final pose and a
grid on the table top.  A click on a frustum shows the camera's note, its capture and the 3DGS picture at
it: stored where the run kept one, else rendered from the Gaussians by ``splat.render`` on demand (the
first such render compiles, seconds on a CPU).  The server listens on ``host`` (default loopback only).
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np

from obact_jax.viewer.data import find_viewer_folders, load_viewer_data
from obact_jax.viewer.scene import camera_colour, render_camera, robot_meshes, score_range, splat_arrays

DEFAULT_PORT = 8080
TABLE_CENTRE = (0.0, 0.5, 0.0)  # sim.aloha's table top: z = 0, 1.8 x 0.9 m around (0, 0.5)
TABLE_SIZE = (1.8, 0.9)
FRUSTUM_SCALE = {"candidate": 0.015}  # metres; every other role FRUSTUM_SCALE_DEFAULT
FRUSTUM_SCALE_DEFAULT = 0.035
THUMB_WIDTH = 160  # images on the frustums are shrunk to this width (a small first message)
PANEL_WIDTH = 320  # images in the panel
# what the panel's checkboxes show and hide, and whether it is shown at first (the infeasible candidates,
# most of the hemisphere, would hide the rest)
LAYERS = {"Gaussians": True, "robot": True, "exploration views": True, "feasible candidates": True,
          "infeasible candidates": False, "initial, refined, reached, demo views": True}
EYE_OFFSET = (0.3, -0.7, 0.5)  # the first view: from the front (-y), above, looking at look_at


def _viser():
    try:
        import viser
    except ImportError as e:
        raise ImportError("obact view needs viser: pip install -e '.[viewer]' (or '.[test]')") from e
    return viser


def _read_png(path: str) -> np.ndarray:
    import cv2
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"could not read image {path!r}")
    return img[..., ::-1].copy()


def _resize(img: np.ndarray, width: int) -> np.ndarray:
    import cv2
    h, w = img.shape[:2]
    if w <= width:
        return img
    return cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


def _wxyz(R: np.ndarray) -> np.ndarray:
    from obact_jax.geometry.host import mat_to_quat
    return np.asarray(mat_to_quat(R), np.float64).reshape(4)


def _layer(cam) -> str:
    """The ``LAYERS`` entry a camera's frustum belongs to."""
    if cam.role == "exploration":
        return "exploration views"
    if cam.role == "candidate":
        return "feasible candidates" if cam.feasible else "infeasible candidates"
    return "initial, refined, reached, demo views"


class RunViewer:
    """The viewer of the runs below ``run_dir`` on a viser server at ``host``:``port`` (``serve`` makes one).
    ``folders``: the viewer folders found; ``current``: the one shown; ``server``: the ``viser.ViserServer``."""

    def __init__(self, run_dir: str | os.PathLike, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 render_on_click: bool = True):
        viser = _viser()
        self.folders = find_viewer_folders(run_dir)
        if not self.folders:
            raise FileNotFoundError(f"no viewer data (views.json) at or below {os.fspath(run_dir)!r}: obact demo "
                                    f"writes it, obact eval --save-views writes it for AV episodes")
        self.run_dir = os.fspath(run_dir)
        self.server = viser.ViserServer(host=host, port=int(port), verbose=False)
        self.server.scene.set_up_direction("+z")
        self._lock = threading.Lock()
        self._renders: list[threading.Thread] = []  # on-demand renders in flight (joined by close)
        self._gaussians = None
        self._data = None
        self.current = ""
        gui = self.server.gui
        labels = [os.path.relpath(f, self.run_dir) for f in self.folders]
        self._title = gui.add_markdown("")
        if len(labels) > 1:
            pick = gui.add_dropdown("run", tuple(labels), initial_value=labels[0])
            pick.on_update(lambda _: self.show(self.folders[labels.index(pick.value)]))
        self._render_box = gui.add_checkbox("render clicked views (3DGS)", initial_value=render_on_click)
        self._layers: dict[str, list] = {k: [] for k in LAYERS}
        self._shown = {}
        for name, on in LAYERS.items():
            box = gui.add_checkbox(name, initial_value=on)
            self._shown[name] = box
            box.on_update(lambda _, n=name: self._set_visible(n))
        self._info = gui.add_markdown("")
        self._selected = gui.add_markdown("*Click a camera to see its image and render.*")
        blank = np.full((60, 80, 3), 255, np.uint8)
        self._image = gui.add_image(blank, label="capture")
        self._render = gui.add_image(blank, label="3DGS render")
        self.show(self.folders[0])

    # -- drawing ---------------------------------------------------------------------------------------
    def show(self, folder: str) -> None:
        """Draw the run of viewer folder ``folder`` (replacing the one shown)."""
        data, gaussians = load_viewer_data(folder)
        with self._lock:
            self._data, self._gaussians, self.current = data, gaussians, folder
        sc = self.server.scene
        sc.reset()
        layers = {k: [] for k in LAYERS}
        sc.add_grid("/table", width=TABLE_SIZE[0], height=TABLE_SIZE[1], position=TABLE_CENTRE, cell_size=0.1,
                    section_size=0.3)
        if gaussians is not None and gaussians.num_gaussians:
            s = splat_arrays(gaussians)
            T = data.T_world_recon
            layers["Gaussians"].append(sc.add_gaussian_splats(
                "/gaussians", centers=s.centres, covariances=s.covariances, rgbs=s.rgb, opacities=s.opacity,
                wxyz=T[:4] / np.linalg.norm(T[:4]), position=T[4:7], scale=float(T[7])))
        if data.robot is not None:
            for link in robot_meshes(data.robot):
                layers["robot"].append(sc.add_mesh_simple(f"/robot/{link.name}", link.vertices, link.faces,
                                                          color=link.rgb))
        lo_hi = score_range(data.cameras)
        observer = str(data.info.get("observer", ""))
        for cam in data.cameras:
            k = cam.intrinsics
            img = None
            if cam.image:
                img = _resize(_read_png(os.path.join(folder, cam.image)), THUMB_WIDTH)
            h = sc.add_camera_frustum(
                f"/cameras/{cam.role}/{cam.name}", fov=k.fovy, aspect=k.width / k.height,
                scale=FRUSTUM_SCALE.get(cam.role, FRUSTUM_SCALE_DEFAULT), color=camera_colour(cam, lo_hi, observer),
                image=img, wxyz=_wxyz(cam.T_world_cam[:3, :3]), position=cam.T_world_cam[:3, 3],
                thickness=0.0015 if cam.role == "candidate" else 0.003)
            h.on_click(lambda event, c=cam: self.select(c.name))
            layers[_layer(cam)].append(h)
        with self._lock:
            self._layers = layers
        for name in LAYERS:
            self._set_visible(name)
        eye = data.look_at + np.array(EYE_OFFSET)
        self.server.initial_camera.position = tuple(eye)
        self.server.initial_camera.look_at = tuple(data.look_at)
        for client in self.server.get_clients().values():
            client.camera.position = tuple(eye)
            client.camera.look_at = tuple(data.look_at)
        self._title.content = f"### {data.title}\n`{os.path.relpath(folder, self.run_dir)}`"
        rows = "\n".join(f"| {k} | {v} |" for k, v in data.info.items())
        n = {r: len(data.of_role(r)) for r in ("exploration", "candidate")}
        self._info.content = (f"| | |\n|---|---|\n{rows}\n\n{n['exploration']} exploration views, {n['candidate']} "
                              "candidates (dark to bright: match score; grey: infeasible). Blue/orange: observer's / "
                              "actor's exploration views; yellow initial, magenta refined, green reached, red located "
                              "demo camera, dark red v*_demo (truth).")

    def _set_visible(self, layer: str) -> None:
        on = bool(self._shown[layer].value)
        for h in self._layers.get(layer, ()):
            h.visible = on

    # -- clicks ----------------------------------------------------------------------------------------
    def select(self, name: str) -> None:
        """Show camera ``name`` of the current run in the panel (what a click on its frustum does)."""
        with self._lock:
            data, folder = self._data, self.current
        cam = next((c for c in data.cameras if c.name == name), None)
        if cam is None:
            raise ValueError(f"no camera {name!r} in {folder}")
        T = cam.T_world_cam
        self._selected.content = (f"**{cam.name}** ({cam.role}): {cam.note}\n\nposition "
                                  f"({T[0, 3]:.3f}, {T[1, 3]:.3f}, {T[2, 3]:.3f}) m")
        blank = np.full((60, 80, 3), 255, np.uint8)
        self._image.image = (_resize(_read_png(os.path.join(folder, cam.image)), PANEL_WIDTH) if cam.image
                             else blank)
        if cam.render:
            self._render.image = _resize(_read_png(os.path.join(folder, cam.render)), PANEL_WIDTH)
        elif self._render_box.value and self._gaussians is not None:
            self._render.image = blank
            t = threading.Thread(target=self._render_later, args=(cam, folder), daemon=True)
            with self._lock:
                self._renders = [r for r in self._renders if r.is_alive()] + [t]
            t.start()
        else:
            self._render.image = blank

    def render(self, name: str) -> np.ndarray:
        """(H, W, 3) uint8: the current run's Gaussians rendered at camera ``name`` (``scene.render_camera``)."""
        with self._lock:
            data, g = self._data, self._gaussians
        if g is None:
            raise ValueError("the current run has no Gaussians")
        cam = next(c for c in data.cameras if c.name == name)
        return (render_camera(data, g, cam) * 255.0 + 0.5).astype(np.uint8)

    def _render_later(self, cam, folder: str) -> None:
        img = self.render(cam.name)
        if self.current == folder:  # the user may have moved on to another run
            self._render.image = _resize(img, PANEL_WIDTH)

    def close(self, timeout: float = 120.0) -> None:
        """Stop serving, after the renders in flight (JAX must not be torn down under them at exit)."""
        with self._lock:
            renders = list(self._renders)
        for t in renders:
            t.join(timeout)
        self.server.stop()


def serve(run_dir: str | os.PathLike, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT, block: bool = True,
          stream=None) -> RunViewer:
    """Serve the viewer of ``run_dir`` on http://host:port; with ``block``, until interrupted (Ctrl-C).
    Returns the ``RunViewer`` (running, when not blocking: ``close()`` it)."""
    v = RunViewer(run_dir, host=host, port=port)
    if stream is not None:
        print(f"obact view: {len(v.folders)} run(s) below {os.path.abspath(os.fspath(run_dir))}; open "
              f"http://{host}:{port} in a browser (Ctrl-C stops)", file=stream, flush=True)
    if not block:
        return v
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        v.close()
    return v


__all__ = ["DEFAULT_PORT", "RunViewer", "serve"]
