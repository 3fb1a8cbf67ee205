"""CLI: `mjx-shm params NAME`, `mjx-shm view`, `mjx-shm render --out PNG`."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mjx_shm.console import gl_message
from mjx_shm.model import anthropometry, builder, params as params_mod


def register(subparsers) -> None:
    """Add the model subcommands to the `mjx-shm` parser."""
    p = subparsers.add_parser("params", help="print a bundled parameter set as YAML")
    p.add_argument("name", choices=params_mod.SETS, help="bundled set")
    p.set_defaults(func=_params)

    variant = argparse.ArgumentParser(add_help=False)
    variant.add_argument("--subject-height", type=float, default=None,
                         help="erect standing height (m), default 1.805")
    variant.add_argument("--subject-mass", type=float, default=None, help="body mass (kg), default 77")
    variant.add_argument("--backrest", choices=("two_blocks", "single"), default="two_blocks")
    variant.add_argument("--params", default="thesis_grid",
                         help="bundled set name or YAML file for the joint values")

    v = subparsers.add_parser("view", parents=[variant], help="open the scene in the MuJoCo viewer")
    v.set_defaults(func=_view)

    r = subparsers.add_parser("render", parents=[variant], help="render the seated model to a PNG")
    r.add_argument("--out", type=Path, required=True, help="output PNG")
    r.add_argument("--width", type=int, default=1280, help="image width in pixels (default 1280)")
    r.add_argument("--height", type=int, default=960,
                   help="image height in pixels (default 960)")
    r.add_argument("--camera", default="front_left",
                   help="camera of the scene (shm_scene.xml) to render from (default front_left)")
    r.set_defaults(func=_render)


def _params(args) -> int:
    header = f"{args.name}: {params_mod.SET_SOURCES[args.name]}\nUnits as noted (Table 2-4)."
    sys.stdout.write(params_mod.get_set(args.name).to_yaml(header))
    return 0


def _load(args):
    if args.params in params_mod.SETS:
        theta = params_mod.get_set(args.params)
    else:
        theta = params_mod.Params.from_yaml(args.params)
    return builder.load_model(
        height=args.subject_height or anthropometry.DEFAULT_HEIGHT,
        mass=args.subject_mass or anthropometry.DEFAULT_MASS,
        backrest=args.backrest, params=theta)


def _view(args) -> int:
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and sys.platform.startswith("linux"):
        print("mjx-shm view: no display (DISPLAY/WAYLAND_DISPLAY unset); "
              "use `mjx-shm render --out model.png` instead", file=sys.stderr)
        return 1
    import mujoco.viewer

    mujoco.viewer.launch(_load(args))
    return 0


def _render(args) -> int:
    """Offscreen render; tries MUJOCO_GL=egl, then osmesa, unless MUJOCO_GL is already set."""
    import subprocess

    if "MUJOCO_GL" in os.environ:
        return _render_here(args)
    # The GL backend is chosen when mujoco first creates a context; try each in a child.
    argv = [sys.executable, "-m", "mjx_shm", "render", "--out", str(args.out),
            "--width", str(args.width), "--height", str(args.height), "--camera", args.camera,
            "--backrest", args.backrest, "--params", args.params]
    argv += [f"--subject-height={args.subject_height}"] if args.subject_height else []
    argv += [f"--subject-mass={args.subject_mass}"] if args.subject_mass else []
    errors = []
    for backend in ("egl", "osmesa"):
        run = subprocess.run(argv, env=os.environ | {"MUJOCO_GL": backend},
                             capture_output=True, text=True)
        if run.returncode == 0:
            print(run.stdout, end="")
            return 0
        errors.append(f"{backend}: {run.stderr.strip().splitlines()[-1:] or run.returncode}")
    print("mjx-shm render: error: no offscreen OpenGL (" + "; ".join(map(str, errors)) + "); "
          "install EGL (`apt-get install libegl1`) or OSMesa (`apt-get install libosmesa6`) "
          "and set MUJOCO_GL=egl or MUJOCO_GL=osmesa, or render on a GPU machine",
          file=sys.stderr)
    return 2


def _render_here(args) -> int:
    import mujoco
    import matplotlib.image

    m = _load(args)
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, args.width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, args.height)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    try:
        renderer = mujoco.Renderer(m, height=args.height, width=args.width)
    except Exception as err:          # the GL backend loaded but gives no context
        print(f"mjx-shm render: error: {gl_message(os.environ['MUJOCO_GL'], err)}",
              file=sys.stderr)
        return 2
    with renderer:
        try:
            renderer.update_scene(d, camera=args.camera)
        except ValueError as err:     # an unknown camera name
            raise ValueError(f"--camera {args.camera!r}: {err}") from None
        image = renderer.render()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(args.out, image)
    print(f"wrote {args.out} ({args.width}x{args.height}, MUJOCO_GL={os.environ['MUJOCO_GL']})")
    return 0
