"""The XLA flags the package sets (mjx_shm.xla): merged into the user's XLA_FLAGS without
overriding a flag the user named, only for jaxlib releases that know them, and accepted by
the installed jaxlib (an unknown flag would abort the first JAX computation). Exact checks.
"""

import os
import subprocess
import sys

from mjx_shm import xla

FLAG = "--xla_cpu_use_fusion_emitters=false"


def test_add_flags_appends_and_keeps_what_the_user_named():
    env = {}
    assert xla.add_flags("--a=1", "--b=2", env=env) == "--a=1 --b=2"
    # a flag named again keeps its first value; a new one is appended
    assert xla.add_flags("--a=3", "--c", env=env) == "--a=1 --b=2 --c"
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true --other=1"}
    assert xla.add_flags(FLAG, env=env) == "--xla_cpu_use_fusion_emitters=true --other=1"


def test_package_flags_only_for_releases_checked():
    cpu = {"JAX_PLATFORMS": "cpu"}
    assert xla.package_flags((0, 10), cpu) == (FLAG,)
    assert xla.package_flags((0, 12), cpu) == (FLAG,)
    assert xla.package_flags((0, 9), cpu) == ()
    assert xla.package_flags((0, 13), cpu) == ()
    assert xla.package_flags((1, 0), cpu) == ()


def test_no_cpu_flag_where_an_accelerator_plugin_starts():
    """A GPU plugin's own XLA aborts on XLA:CPU's flags: with a plugin installed the flag is
    set only when JAX_PLATFORMS names the CPU alone."""
    assert xla.package_flags((0, 11), {}, plugins=True) == ()
    assert xla.package_flags((0, 11), {"JAX_PLATFORMS": "cuda,cpu"}, plugins=True) == ()
    assert xla.package_flags((0, 11), {"JAX_PLATFORMS": "cpu"}, plugins=True) == (FLAG,)
    assert xla.package_flags((0, 11), {"JAX_PLATFORMS": " cpu "}, plugins=True) == (FLAG,)
    assert xla.package_flags((0, 11), {}, plugins=False) == (FLAG,)


def test_plugins_are_found_as_jax_finds_them(tmp_path, monkeypatch):
    """A module in the `jax_plugins` namespace package counts as a plugin."""
    monkeypatch.setattr(xla.metadata, "entry_points", lambda group: ())
    monkeypatch.syspath_prepend(str(tmp_path))
    assert not xla.accelerator_plugins() or _installed_plugin()
    (tmp_path / "jax_plugins" / "fake_gpu").mkdir(parents=True)
    (tmp_path / "jax_plugins" / "fake_gpu" / "__init__.py").write_text("")
    import importlib
    importlib.invalidate_caches()
    assert xla.accelerator_plugins()


def _installed_plugin() -> bool:
    import importlib.util
    return importlib.util.find_spec("jax_plugins") is not None


def _run(code: str, xla_flags: str | None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    env["JAX_PLATFORMS"] = "cpu"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL)


def test_importing_the_package_sets_the_flags_and_jaxlib_accepts_them():
    code = ("import os, mjx_shm, jax.numpy as jnp; print(float(jnp.arange(3.0).sum()));"
            "print(os.environ['XLA_FLAGS'])")
    out = _run(code, None)
    assert out.returncode == 0, out.stderr
    value, flags = out.stdout.split("\n")[:2]
    assert value == "3.0"
    assert flags.split() == list(xla.package_flags())
    # the user's own choice stands
    out = _run(code, "--xla_cpu_use_fusion_emitters=true")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[1] == "--xla_cpu_use_fusion_emitters=true"
