"""CLI: `mjx-shm params NAME`, `mjx-shm view`, `mjx-shm render --out PNG`."""

from __future__ import annotations

import argparse
import math
import os
import sys

from mjx_shm import files
from mjx_shm.console import gl_message
from mjx_shm.model import anthropometry, builder, params as params_mod


def register(subparsers) -> None:
    """Add the model subcommands to the `mjx-shm` parser."""
    p = subparsers.add_parser(
        "params", help="print a bundled parameter set as YAML",
        description="Print one of the bundled sets of the 32 Table 2-4 parameters as YAML "
                    "(name: value  # unit), e.g. as the start of a parameter file for "
                    "--params.")
    p.add_argument("name", choices=params_mod.SETS, help="bundled set")
    p.set_defaults(func=_params)

    variant = argparse.ArgumentParser(add_help=False)
    variant.add_argument("--subject-height", type=positive, default=None,
                         help="erect standing height (m, > 0), default 1.805")
    variant.add_argument("--subject-mass", type=positive, default=None,
                         help="body mass (kg, > 0), default 77")
    variant.add_argument("--backrest", choices=("two_blocks", "single"), default="two_blocks",
                         help="backrest contact: two blocks (Sto, Dsb and Sth, Dss; the "
                              "default) or a single block")
    variant.add_argument("--params", default="thesis_grid",
                         help="bundled set name or a YAML file of all 32 joint and contact values")
    variant.add_argument("--base", metavar="SET",
                         help="bundled set that completes a --params file lacking some names "
                              "(default: such a file is refused)")

    v = subparsers.add_parser("view", parents=[variant], help="open the scene in the MuJoCo viewer",
                              description="Open the seated model on its seat in MuJoCo's "
                                          "interactive viewer (needs a display).")
    v.set_defaults(func=_view)

    r = subparsers.add_parser("render", parents=[variant], help="render the seated model to a PNG",
                              description="Render the seated model on its seat to a PNG "
                                          "image, offscreen (MUJOCO_GL=egl or osmesa; unset, "
                                          "egl is tried, then osmesa).")
    r.add_argument("--out", required=True, help="output image (.png)")
    r.add_argument("--width", type=_pixels, default=1280,
                   help=f"image width in pixels, 1-{MAX_PIXELS} (default 1280)")
    r.add_argument("--height", type=_pixels, default=960,
                   help=f"image height in pixels, 1-{MAX_PIXELS} (default 960)")
    r.add_argument("--camera", default="front_left",
                   help="camera of the scene (shm_scene.xml) to render from (default front_left)")
    r.set_defaults(func=_render)


MAX_PIXELS = 8192        # an image side; 8192 x 8192 RGB is 192 MiB


def _pixels(text: str) -> int:
    """An image side in pixels: an integer in 1..MAX_PIXELS (argparse type)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of pixels, got {text!r}")
    if not 1 <= value <= MAX_PIXELS:
        raise argparse.ArgumentTypeError(f"must be 1-{MAX_PIXELS} pixels, got {value}")
    return value


def positive(text: str) -> float:
    """argparse type of a body size: a finite number > 0 (0 is no default, issue 32)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def _params(args) -> int:
    header = f"{args.name}: {params_mod.SET_SOURCES[args.name]}\nUnits as noted (Table 2-4)."
    sys.stdout.write(params_mod.get_set(args.name).to_yaml(header))
    return 0


def _load(args):
    source = params_mod.load_params(args.params, args.base)
    return source, builder.load_model(
        height=anthropometry.DEFAULT_HEIGHT if args.subject_height is None else args.subject_height,
        mass=anthropometry.DEFAULT_MASS if args.subject_mass is None else args.subject_mass,
        backrest=args.backrest, params=source.params)


def _view(args) -> int:
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and sys.platform.startswith("linux"):
        print("mjx-shm view: no display (DISPLAY/WAYLAND_DISPLAY unset); "
              "use `mjx-shm render --out model.png` instead", file=sys.stderr)
        return 1
    import mujoco.viewer

    mujoco.viewer.launch(_load(args)[1])
    return 0


def _checked(args):
    """The model to render, after every check of the user's options (issue 32: each was
    reported as a missing OpenGL): the output file, the parameter set, the camera.

    Raises:
      ValueError, FileNotFoundError: one line naming the option.
    """
    import mujoco

    args.out = files.check_target(args.out, (".png",))
    source, m = _load(args)
    if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, args.camera) < 0:
        cameras = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]
        raise ValueError(f"--camera {args.camera!r}: no such camera in the scene "
                         f"(shm_scene.xml has {', '.join(cameras) or 'none'})")
    return source, m


def _render(args) -> int:
    """Offscreen render; tries MUJOCO_GL=egl, then osmesa, unless MUJOCO_GL is already set.
    The user's options are checked first, here: a child's failure is then the OpenGL's."""
    import subprocess

    # a bad parameter set is the user's error, told here, not as a GL failure of the children
    params_mod.load_params(args.params, args.base)
    if "MUJOCO_GL" in os.environ:
        return _render_here(args)
    _checked(args)
    # The GL backend is chosen when mujoco first creates a context; try each in a child.
    argv = [sys.executable, "-m", "mjx_shm", "render", "--out", str(args.out),
            "--width", str(args.width), "--height", str(args.height), "--camera", args.camera,
            "--backrest", args.backrest, "--params", args.params]
    argv += [f"--subject-height={args.subject_height}"] if args.subject_height is not None else []
    argv += [f"--subject-mass={args.subject_mass}"] if args.subject_mass is not None else []
    argv += [f"--base={args.base}"] if args.base is not None else []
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

    source, m = _checked(args)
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
        renderer.update_scene(d, camera=args.camera)
        image = renderer.render()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    files.atomic_write(args.out, lambda tmp: matplotlib.image.imsave(tmp, image, format="png"))
    print(f"wrote {args.out} ({args.width}x{args.height}, MUJOCO_GL={os.environ['MUJOCO_GL']}, "
          f"parameters {source.label()})")
    return 0
