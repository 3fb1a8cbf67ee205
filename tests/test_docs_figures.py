"""The settled body's figures in docs/simulation.md ("Settling") are the code's (issue 34).

Every number of that section's "Measured" paragraph and its two tables (settle times, body
mass and weight, contact forces and depths of the bundled sets) is recomputed here with the
native backend at the default settings, and the settling settings it quotes with the code's
defaults. Tolerance: a quoted figure may differ from the recomputed value by at most one unit
of its last printed digit (so rounding on another machine never fails it, and any change of
the model that moves a figure does). When the model changes, the failure lists the figures
to write into the document.

About 5 s on the 2-core machine once the native library is cached (tests/test_native.py
builds the same one).
"""

from __future__ import annotations

import re
from pathlib import Path

import mujoco
import numpy as np
import pytest

from mjx_shm.model import names, params
from mjx_shm.simulate.engines import native, rollout
from mjx_shm.simulate.physics import contact

DOC = Path(__file__).resolve().parents[1] / "docs" / "simulation.md"
NUMBER = r"[-+]?\d+(?:\.\d+)?"

pytestmark = pytest.mark.skipif(native.compiler() is None, reason="no C compiler")


def _section(title: str) -> str:
    text = DOC.read_text()
    start = text.index(f"\n## {title}")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def _table(section: str, header_start: str) -> list[list[str]]:
    """Cells of the rows of the markdown table whose header row starts with `header_start`."""
    lines = section.splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith(f"| {header_start} |"))
    rows = []
    for line in lines[first + 2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def _close(quoted: str, value: float) -> bool:
    """`quoted` (a printed number) within one unit of its last digit of `value`."""
    digits = len(quoted.split(".")[1]) if "." in quoted else 0
    return abs(float(quoted) - value) <= 10.0 ** -digits * (1 + 1e-9)


@pytest.fixture(scope="module")
def settled():
    """{set name: figures of the settled body} at the default SimConfig (1 ms)."""
    sim = native.NativeSimulator(rollout.SimConfig(), threads=1)
    pairs = list(sim.geom.names)
    out = {}
    for name in params.SETS:
        theta = params.get_set(name).to_array()
        q, z, t_settle = sim.settle(theta)
        m = sim.row_model(theta)
        d = mujoco.MjData(m)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        k, c = (np.asarray(x, dtype=float) for x in params.contact_coefficients(theta,
                                                                                 sim.fixed))
        state = contact.contact_forces(sim.geom, d.xpos, d.xmat.reshape(-1, 3, 3), d.cvel,
                                       d.subtree_com[m.body_rootid], np.zeros(3), np.zeros(3),
                                       k, c, z, sim.config.contact_law, sim.config.timestep)
        mass = mujoco.mj_getTotalmass(m)
        weight = mass * -m.opt.gravity[2]
        out[name] = dict(
            settle_time=float(t_settle), mass=mass, weight=weight,
            balance=100.0 * (state["force"][:, 2].sum() / weight - 1.0),
            **{f"{key}:{p}": float(v) for key, values in (
                ("normal", state["normal_force"]), ("vertical", state["force"][:, 2]),
                ("fore_aft", state["force"][:, 0]), ("depth", 1e3 * state["penetration"]))
               for p, v in zip(pairs, values)})
    return out


def test_pairs_are_the_models():
    assert [p[0] for p in names.CONTACT_PAIRS] == ["C1", "C2_lower", "C2_upper", "C3", "C4",
                                                   "C5_r", "C5_l"]


def test_one_unit_of_the_last_digit():
    assert _close("0.35", 0.3549) and _close("0.35", 0.36) and not _close("0.35", 0.3601)
    assert _close("-0.090", -0.0905) and not _close("-0.090", -0.092)
    assert _close("680", 679.8) and not _close("680", 678.9)


def test_settling_paragraph_and_tables(settled):
    section = _section("Settling")
    wrong = []

    def check(what, quoted, value):
        if not _close(quoted, value):
            wrong.append(f"{what}: the document says {quoted}, the code gives {value:.6g}")

    body = re.search(rf"The body \(({NUMBER}) kg, ({NUMBER}) N\)", section)
    assert body, "docs/simulation.md, Settling: no sentence 'The body (M kg, W N)'"
    grid = settled["thesis_grid"]
    check("body mass (kg)", body.group(1), grid["mass"])
    check("body weight (N)", body.group(2), grid["weight"])

    rows = _table(section, "set")
    assert [r[0] for r in rows] == list(params.SETS), "one row per bundled set"
    for name, t_settle, depth, balance in rows:
        check(f"{name}: settle time (s)", t_settle, settled[name]["settle_time"])
        check(f"{name}: lower backrest depth (mm)", depth, settled[name]["depth:C2_lower"])
        check(f"{name}: vertical forces against the weight (%)", balance.rstrip(" %"),
              settled[name]["balance"])

    rows = _table(section, "pair")
    listed = []
    for label, *cells in rows:
        pairs = [p.strip() for p in label.split("(")[0].split(",")]
        listed += pairs
        for pair in pairs:
            for key, quoted in zip(("normal", "vertical", "fore_aft", "depth"), cells):
                check(f"thesis_grid {pair}: {key}", quoted, grid[f"{key}:{pair}"])
    assert sorted(listed) == sorted(p[0] for p in names.CONTACT_PAIRS), "one row per pair"
    assert not wrong, "docs/simulation.md, Settling, is stale:\n" + "\n".join(wrong)


def test_every_contact_presses_the_lower_backrest_least(settled):
    # "comes to rest on all seven contacts, none separated; the lower backrest presses least"
    for name, fig in settled.items():
        depths = {p[0]: fig[f"depth:{p[0]}"] for p in names.CONTACT_PAIRS}
        assert min(depths.values()) > 0, name
        assert min(depths, key=depths.get) == "C2_lower", name
        assert all(fig[f"normal:{p[0]}"] > 0 for p in names.CONTACT_PAIRS), name


def test_quoted_settling_settings_are_the_defaults():
    section = _section("Settling")
    cfg = rollout.SimConfig()
    quoted = {
        "settle_tau": re.search(rf"tau = ({NUMBER}) s \(`SimConfig.settle_tau`\)", section),
        "settle_chunk": re.search(rf"`settle_chunk` = ({NUMBER}) steps", section),
        "settle_tol": re.search(r"`settle_tol` = ([\d.e-]+)", section),
        "settle_time": re.search(rf"`settle_time` \(({NUMBER}) s by default\)", section),
    }
    for key, match in quoted.items():
        assert match, f"docs/simulation.md, Settling: {key} is not quoted as expected"
        assert float(match.group(1)) == getattr(cfg, key), key
    onset = re.search(rf"first ({NUMBER}) mm of penetration \(`DAMPING_ONSET`\)", DOC.read_text())
    assert onset and float(onset.group(1)) * 1e-3 == pytest.approx(contact.DAMPING_ONSET)
