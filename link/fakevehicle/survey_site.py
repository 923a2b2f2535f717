"""A synthetic site to survey: tags on the four walls of a room, installed off their design
poses by an installation-error level, and a walk-through of camera poses that looks at them.

The design map is what a plan says; the installed poses (the truth the renderer draws) are
the design perturbed as the fake vehicle's ``--install`` levels perturb a map
(link.fakevehicle.scenario.sample_tag_poses: ``T_it = exp(eps^) T_bar_it``, eps ~ N(0, Sigma)
in the world frame, eq. [16]). ``ALL_HIGH`` is the paper's all-high level
(configs/scenarios/sls.toml ``[install.all-high]``).

``python -m link.fakevehicle.survey_site --out DIR`` writes the rendered walk-through as PNG
frames, its camera calibration, the design map (with the all-high Sigma_tau it was drawn
with) and the installed (true) map, for
``tagnav survey`` to be run on (docs/site-survey.md).

The 20-tag room is also a flight scenario (configs/scenarios/room20.toml); its map,
configs/maps/room20.toml, is :func:`design_map` written by :func:`design_map_toml`
(``python -m link.fakevehicle.survey_site --design-map configs/maps/room20.toml``;
tests/test_survey.py checks that the shipped file is what this module draws).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from estimator import lie
from estimator.camera import Camera
from estimator.tagmap import Tag, TagMap, tag_corners

#: The paper's all-high installation error (world frame, [rho; phi]): 5 cm in x and z, 5 deg about y.
ALL_HIGH = np.diag([0.05 ** 2, 0.0, 0.05 ** 2, 0.0, math.radians(5.0) ** 2, 0.0])
ROOM = (3.0, 2.5)          # half extents (m) of the room: walls at x = +-3, y = +-2.5
TAG_SIZE = 0.24


#: The survey's camera: a 1.2 MP video (a phone's or an action camera's), where the site's
#: 0.24 m tags' edges are 35-150 px (median 84) along the walk; the 640x480 default of survey_camera is a
#: drone's stream, where they are 20-75 px (median 42) and the chain of views around the room drifts by
#: up to 2.5 cm (docs/site-survey.md).
SURVEY_RESOLUTION = (1280, 960)


def survey_camera(width: int = 640, height: int = 480, model: str = "radtan") -> Camera:
    """A camera with real distortion (90 degrees across)."""
    f = 0.5 * width
    K = np.array([[f, 0, width / 2 - 3.5], [0, f * 1.002, height / 2 + 2.25], [0, 0, 1]])
    if model == "fisheye":
        return Camera(K=K, width=width, height=height, dist=np.array([0.05, -0.01, 0.002, 0.0]), model="fisheye",
                      name="survey")
    return Camera(K=K, width=width, height=height, dist=np.array([-0.12, 0.05, 0.0005, -0.0003, 0.0]),
                  model="radtan", name="survey")


def design_map(n_tags: int = 20, size: float = TAG_SIZE, family: str = "tag36h11") -> TagMap:
    """``n_tags`` tags spread over the four walls at 1.2-1.8 m, faces toward the room."""
    X, Y = ROOM
    walls = [  # (point on the wall at u, yaw of rpy [90, 0, yaw], wall length)
        (lambda u: (u, Y), 0.0, 2 * X),        # wall y = +Y, faces -y
        (lambda u: (X, -u), -90.0, 2 * Y),     # wall x = +X, faces -x
        (lambda u: (-u, -Y), 180.0, 2 * X),    # wall y = -Y, faces +y
        (lambda u: (-X, u), 90.0, 2 * Y),      # wall x = -X, faces +x
    ]
    perimeter = sum(w[2] for w in walls)
    tags = {}
    for n in range(n_tags):
        s = (n + 0.5) * perimeter / n_tags
        for point, yaw, length in walls:  # noqa: B007 (the wall the loop stops at is used after it)
            if s <= length:
                break
            s -= length
        u = s - 0.5 * length
        x, y = point(u)
        z = 1.5 + 0.3 * math.sin(2.3 * n)
        R = lie.euler_zyx_to_rotation(math.radians(90.0), 0.0, math.radians(yaw))
        tags[n] = Tag(n, size, lie.make_transform(R, np.array([x, y, z])))
    return TagMap(family, tags, "design")


def design_map_toml(n_tags: int = 20) -> str:
    """:func:`design_map` as a map TOML file (docs/tag-map.md): each tag's centre and its
    ``rpy_deg`` (ZYX: ``[90, 0, yaw]``, a tag upright on a wall), floats written to round trip."""
    design = design_map(n_tags)
    lines = [
        f"# The survey site's room (link/fakevehicle/survey_site.py, design_map({n_tags})): {n_tags} tag36h11 tags of",
        f"# {TAG_SIZE} m on the four walls of a {2 * ROOM[0]:g} x {2 * ROOM[1]:g} m room (walls at x = +-{ROOM[0]:g}, "
        f"y = +-{ROOM[1]:g}), at 1.2-1.8 m,",
        "# faces toward the room. The design: where the plan puts the tags (Sigma_tau = 0 here; the",
        "# scenario configs/scenarios/room20.toml says how far they are installed from it).",
        "# Written by: python -m link.fakevehicle.survey_site --design-map configs/maps/room20.toml",
        f'family = "{design.family}"',
        f'name = "room{n_tags}"',
        f"default_size = {TAG_SIZE!r}",
    ]
    for i in design.ids:
        T = design[i].T_it
        rpy = [round(math.degrees(a), 9) + 0.0 for a in lie.rotation_to_euler_zyx(T[:3, :3])]
        lines += ["", "[[tags]]", f"id = {i}", f"position = [{', '.join(repr(round(float(v), 12) + 0.0) for v in T[:3, 3])}]",
                  f"rpy_deg = [{', '.join(repr(v) for v in rpy)}]"]
    return "\n".join(lines) + "\n"


def installed_map(design: TagMap, Sigma=ALL_HIGH, seed: int = 0) -> TagMap:
    """The design perturbed by ``Sigma`` (world frame, eq. [16]), one draw per tag."""
    from link.fakevehicle.scenario import sample_tag_poses

    ids = design.ids
    T = sample_tag_poses(design, ids, np.repeat(np.asarray(Sigma, float)[None], len(ids), axis=0),
                         np.random.default_rng(seed), 1)[0]
    return TagMap(design.family, {i: Tag(i, design[i].size, T[n]) for n, i in enumerate(ids)}, "installed")


def walk(n_keyframes: int, margin: float = 1.6, seed: int = 1) -> np.ndarray:
    """Camera poses T_ci (n, 4, 4), map -> camera (OpenCV optical frame): two laps of a
    rectangle ``margin`` from the walls, looking at the nearest wall, with the height, the
    heading (+-30 degrees) and the tilt varied so that each tag is seen from several sides."""
    X, Y = ROOM[0] - margin, ROOM[1] - margin
    rng = np.random.default_rng(seed)
    sides = [((-X, Y), (X, Y), math.pi / 2), ((X, Y), (X, -Y), 0.0), ((X, -Y), (-X, -Y), -math.pi / 2),
             ((-X, -Y), (-X, Y), math.pi)]
    lengths = np.array([math.dist(a, b) for a, b, _ in sides])
    out = np.empty((n_keyframes, 4, 4))
    for k in range(n_keyframes):
        s = (2 * lengths.sum() * k / n_keyframes) % lengths.sum()
        n = int(np.searchsorted(np.cumsum(lengths), s, side="right"))
        a, b, yaw0 = sides[n]
        f = (s - (np.cumsum(lengths)[n] - lengths[n])) / lengths[n]
        c = np.array([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), 1.5 + 0.2 * math.sin(0.9 * k)])
        yaw = yaw0 + math.radians(30.0) * math.sin(0.7 * k) + rng.normal(0, 0.03)
        pitch = 0.1 * math.sin(1.3 * k)
        d = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)])
        z = d / np.linalg.norm(d)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R_ic = np.column_stack([x, y, z]) @ lie.so3_exp(np.array([0.0, 0.0, 0.1 * math.sin(2.1 * k)]))
        out[k] = lie.se3_inverse(lie.make_transform(R_ic, c))
    return out


def render_walk(camera: Camera, installed: TagMap, T_ci, noise_sigma: float = 2.0, blur: float = 0.0, seed: int = 0,
                progress=None):
    """Rendered grey frames (n, H, W) of the installed tags from the poses T_ci."""
    from link.fakevehicle.render import Renderer

    r = Renderer(camera, installed, seed=seed, noise_sigma=noise_sigma, blur=blur)
    frames = []
    for k, T in enumerate(T_ci):
        frames.append(r.render(T))
        if progress and (k + 1) % 50 == 0:
            progress(f"rendered {k + 1} / {len(T_ci)} frames")
    return frames


def main(argv=None) -> int:
    import cv2

    from estimator.tagmap import tagmap_to_toml
    from link.fakevehicle.render import image_size

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", help="folder: frames/NNNN.png, camera.yaml, design.toml, installed.toml")
    p.add_argument("--design-map", metavar="FILE", help="only write the design map of --tags tags to FILE (TOML)")
    p.add_argument("--tags", type=int, default=20)
    p.add_argument("--keyframes", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default="radtan", choices=("radtan", "fisheye"))
    p.add_argument("--resolution", type=int, nargs=2, default=list(SURVEY_RESOLUTION), metavar=("W", "H"),
                   help="the camera's image size (default: %(default)s)")
    p.add_argument("--h264-crf", type=int, default=None,
                   help="also write walk.mp4: the frames as H.264 (libx264 at this CRF, e.g. 23), as a stream is")
    a = p.parse_args(argv)
    if a.design_map:
        Path(a.design_map).write_text(design_map_toml(a.tags))
        print(f"{a.design_map}: the design map of {a.tags} tags")
        return 0
    if not a.out:
        p.error("--out (or --design-map) is required")
    out = Path(a.out)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    cam = survey_camera(a.resolution[0], a.resolution[1], model=a.model)
    design = design_map(a.tags)
    inst = installed_map(design, seed=a.seed)
    frames = render_walk(cam, inst, walk(a.keyframes, seed=a.seed + 1), seed=a.seed, progress=print)
    for k, img in enumerate(frames):
        cv2.imwrite(str(out / "frames" / f"{k:04d}.png"), img)
    if a.h264_crf is not None:
        import av

        video = av.open(str(out / "walk.mp4"), "w")
        st = video.add_stream("libx264", rate=10)
        st.width, st.height = image_size(cam)
        st.pix_fmt = "yuv420p"
        st.options = {"crf": str(a.h264_crf)}
        for img in frames:
            for pkt in st.encode(av.VideoFrame.from_ndarray(img, format="gray").reformat(format="yuv420p")):
                video.mux(pkt)
        for pkt in st.encode():
            video.mux(pkt)
        video.close()
    # the plan's poses with the installation tolerance it states (the level drawn from)
    (out / "design.toml").write_text(tagmap_to_toml(design.with_sigma(ALL_HIGH)))
    (out / "installed.toml").write_text(tagmap_to_toml(inst))
    write_calibration(cam, out / "camera.yaml")
    print(f"{out}: {a.keyframes} frames of {a.tags} tags; design.toml, installed.toml (truth), camera.yaml")
    return 0


def write_calibration(cam: Camera, path) -> None:
    """``cam`` as an OpenCV FileStorage YAML (what ``tagnav calibrate`` writes and
    ``camera.calibration`` and ``tagnav survey --calibration`` read)."""
    import cv2

    from link.fakevehicle.render import image_size

    fisheye = cam.model == "fisheye"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    width, height = image_size(cam)
    fs.write("image_width", width)
    fs.write("image_height", height)
    fs.write("camera_matrix", cam.K)
    fs.write("distortion_model", "fisheye" if fisheye else "radtan")
    fs.write("distortion_coefficients", cam.dist[:4] if fisheye else cam.dist[:5].reshape(1, -1))
    fs.release()


def simulated_keyframes(cam, installed, T_ci, sigma_px: float, rng) -> list:
    """Keyframes of ideal corners (Gaussian noise ``sigma_px``, no renderer or detector) of the
    installed tags seen from the camera poses ``T_ci``: what the survey adjusts, for its
    statistics and its benchmark."""
    keys = []
    for T in T_ci:
        obs = {}
        for i in installed.ids:
            p = lie.transform_points(T @ installed[i].T_it, tag_corners(installed[i].size))
            normal = (T @ installed[i].T_it)[:3, 2]
            if np.any(p[:, 2] < 0.2) or normal @ p.mean(axis=0) >= 0:
                continue
            uv = cam.project_ideal(p)
            if np.all(cam.in_image(cam.distort(uv), margin=3)):
                obs[i] = uv + rng.normal(0, sigma_px, uv.shape)
        keys.append(obs)
    return keys


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

