"""The command line as a user runs it: real processes, JSON out, one-line errors with exit status 2."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BASE = ["--radius-m", "10.7", "--step-m", "10.7", "--dtoa-sigma-m", "0.538"]


ENV = {k: v for k, v in os.environ.items() if not k.startswith("AOA_")}
ROOT = Path(__file__).resolve().parents[1]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "aoa_rescue.cli", *args], capture_output=True, text=True, timeout=300, env=ENV
    )


def test_design_json_for_drf() -> None:
    p = run(
        "design", "--formation", "drf", "--stops", "5", *BASE, "--trials", "20000", "--seed", "3", "--json"
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    for key in ("formation", "stops", "psi_opt_deg", "var_deg2", "var_se_deg2", "crlb_deg2"):
        assert key in out
    assert out["formation"] == "drf"
    assert out["stops"] == 5
    assert 20.0 < out["psi_opt_deg"] < 40.0
    assert out["var_deg2"] == pytest.approx(out["crlb_deg2"], rel=0.1)


def test_design_json_for_trf_with_fixed_phi0() -> None:
    p = run(
        "design",
        "--formation",
        "trf",
        "--stops",
        "3",
        *BASE,
        "--phi0-deg",
        "30",
        "--trials",
        "20000",
        "--json",
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["psi_opt_deg"] is None
    assert out["phi0_deg"] == pytest.approx(30.0)


def test_design_target_chooses_the_smallest_k() -> None:
    p = run("design", "--formation", "trf", *BASE, "--target-std-deg", "0.5", "--trials", "20000", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["stops"] == 5  # analytic: σ²/ΣL² first below 0.25 deg² at K = 5
    assert out["var_deg2"] <= 0.25


def test_design_human_output() -> None:
    p = run("design", "--formation", "drf", "--stops", "4", *BASE, "--trials", "5000")
    assert p.returncode == 0, p.stderr
    assert "ψ_opt" in p.stdout
    assert "CRLB" in p.stdout


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (
            [
                "design",
                "--formation",
                "drf",
                "--stops",
                "5",
                "--radius-m",
                "0",
                "--step-m",
                "1",
                "--dtoa-sigma-m",
                "1",
            ],
            "radius_m",
        ),
        (
            [
                "design",
                "--formation",
                "drf",
                "--stops",
                "5",
                "--radius-m",
                "5",
                "--step-m",
                "-1",
                "--dtoa-sigma-m",
                "1",
            ],
            "step_m",
        ),
        (
            [
                "design",
                "--formation",
                "drf",
                "--stops",
                "5",
                "--radius-m",
                "5",
                "--step-m",
                "1",
                "--dtoa-sigma-m",
                "nan",
            ],
            "dtoa_sigma_m",
        ),
        (["design", "--formation", "drf", "--stops", "0", *BASE], "--stops"),
        (["design", "--formation", "trf", "--stops", "0", *BASE], "stops"),
        (["design", "--formation", "drf", *BASE], "--stops"),
        (["design", "--formation", "drf", "--stops", "3", *BASE, "--trials", "0"], "trials"),
        (["design", "--formation", "ring", "--stops", "3", *BASE], "invalid choice"),
        (["design", "--formation", "drf", "--stops", "x", *BASE], "invalid int"),
        (["design", "--formation", "drf", "--stops", "3", *BASE, "--phi0-deg", "inf"], "phi0"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args: list[str], needle: str) -> None:
    p = run(*args)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert needle in last
    assert p.stdout == ""


@pytest.mark.slow
def test_figures_write_png_and_csv(tmp_path: Path) -> None:
    p = run("figures", "--out", str(tmp_path), "--trials", "2000", "--no-claims")
    assert p.returncode == 0, p.stderr
    for stem in ("fig2", "fig3a", "fig3b"):
        assert (tmp_path / f"{stem}.png").stat().st_size > 10_000
        assert (tmp_path / f"{stem}.csv").exists()
    with (tmp_path / "fig2.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 11 * 181
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["per_k"]["uniform-53.8"]["K"] == list(range(2, 13))
    # not a terminal: a plain line per step, not silence until the end
    lines = [x for x in p.stdout.splitlines() if x.startswith("sweeps: ")]
    assert len(lines) == 44 and lines[-1].startswith("sweeps: 44/44 rows")


@pytest.mark.slow
def test_parallel_sweeps_equal_the_serial_sweep() -> None:
    """Each (sweep, K) job draws from its own seed: two processes give the serial result bit for bit."""
    from aoa_rescue.studies.figures import PAPER, sweep, sweeps_parallel

    ks = (3, 5)
    par = sweeps_parallel(
        {"a": (PAPER.sigma_m, None), "b": (PAPER.sigma_m, 0.0)}, ks=ks, trials=3000, workers=2
    )
    assert np.array_equal(par["a"].var_deg2, sweep(PAPER.sigma_m, ks=ks, trials=3000).var_deg2)
    assert np.array_equal(par["b"].var_deg2, sweep(PAPER.sigma_m, ks=ks, trials=3000, phi0_deg=0.0).var_deg2)


def test_claims_table_reads_the_committed_summary() -> None:
    """The table `figures` ends with, from docs/figures/summary.json: the verdicts docs/reproduction.md
    states (K differs from the paper's 7 and 9, ξ_opt agrees, the TRF does not beat the optimised DRF)."""
    from aoa_rescue.studies.figures import claims_table

    summary = json.loads((ROOT / "docs" / "figures" / "summary.json").read_text())
    rows = {claim: (paper, ours, verdict) for claim, paper, ours, verdict in claims_table(summary)}
    assert rows["K for var < 1 deg², c·σn = 53.8 cm"][2] == "differs"
    assert rows["K for var < 1 deg², c·σn = 53.8 cm"][1].startswith("5 (uniform φ0)")
    assert rows["OP-2: ξ_opt = ±90°"][2] == "agrees"
    assert rows["TRF better than DRF at equal measurements (Fig. 3a)"][2] == "differs"
    assert rows["var[Â0] = 2c²σn²/ΣL²(k) for the TRF (eq. 10)"][2] == "agrees"


@pytest.mark.slow
def test_bad_files_and_keys_are_one_line_and_exit_2(tmp_path: Path) -> None:
    """Each case a new user hit as a traceback: now one line naming the thing, exit 2, nothing on stdout."""
    scenario = str(ROOT / "missions" / "single-trf.toml")
    afile = tmp_path / "afile"
    afile.write_text("x")
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"not a database at all" * 50)
    empty = tmp_path / "empty.db"
    from aoa_rescue.store import Store

    with Store(empty):
        pass
    missing = str(tmp_path / "no-such-key")
    home = ["--home", "46.5,6.5"]
    cases = [
        (
            [
                "fake-vehicle",
                "--sysid",
                "1",
                "--listen",
                "udpin:127.0.0.1:1",
                *home,
                "--signing-key",
                missing,
            ],
            "no-such-key",
        ),
        (["fake-vehicle", "--sysid", "1", "--listen", "tcp:nowhere", *home], "link 'tcp:nowhere'"),
        (
            ["run", scenario, "--simulate", "--signing-key", missing, "--out", str(tmp_path / "o")],
            "no-such-key",
        ),
        (["replay", str(junk)], "not an aoa-rescue operation store"),
        (["replay", str(tmp_path)], "operation.db: no such store"),
        (["replay", str(empty)], "the store is empty"),
        (["figures", "--out", str(afile)], "exists and is not a directory"),
        (["run", scenario, "--out", str(tmp_path / "p")], "the scenario names no broker"),
        (
            [
                "collect",
                scenario,
                "--db",
                str(tmp_path / "k.db"),
                "--op",
                "x",
                "--broker",
                "mqtt://127.0.0.1:9",
            ],
            "no report key in $AOA_REPORT_KEY_ALPHA",
        ),
        (
            ["onboard", scenario, "--team", "zulu", "--vehicle", "cr", "--link", "udpout:127.0.0.1:9"],
            "--team 'zulu'",
        ),
        (
            ["onboard", scenario, "--team", "alpha", "--vehicle", "cr", "--link", "/dev/ttyX:9"],
            "link '/dev/ttyX:9'",
        ),
        (
            ["onboard", scenario, "--team", "alpha", "--vehicle", "cr", "--link", "udpout:127.0.0.1:9"],
            "onboard needs a named broker",
        ),
        *(
            (
                [
                    "onboard",
                    scenario,
                    "--team",
                    "alpha",
                    "--vehicle",
                    "cr",
                    "--link",
                    "udpout:127.0.0.1:9",
                    "--broker",
                    "mqtt://127.0.0.1:9",
                    "--receiver",
                    bad,
                ],
                "expected serial:DEVICE:BAUD",
            )
            for bad in ("serial:nonsense", "serial:udpout:127.0.0.1:9")
        ),
    ]
    for args, needle in cases:
        p = run(*args)
        assert p.returncode == 2, (args, p.stderr)
        assert "Traceback" not in p.stderr and p.stdout == "", (args, p.stderr)
        assert needle in p.stderr.strip().splitlines()[-1], (args, p.stderr)
    for args, needle in (
        (["--out", str(afile)], "exists and is not a directory"),
        (["--out", str(tmp_path / "q"), "--upload", "--signing-key", missing], "no-such-key"),
    ):
        p = subprocess.run(
            [
                sys.executable,
                "-c",
                "import sys; from aoa_rescue.cli import plan_mission_main as m; sys.exit(m())",
                scenario,
                *args,
            ],
            capture_output=True,
            text=True,
            timeout=120,
            env=ENV,
        )
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        assert needle in p.stderr.strip().splitlines()[-1], p.stderr


def _edited(tmp_path: Path, name: str, old: str, new: str) -> str:
    text = (ROOT / "missions" / f"{name}.toml").read_text()
    assert old in text
    path = tmp_path / f"{name}-{len(list(tmp_path.iterdir()))}.toml"
    path.write_text(text.replace(old, new, 1))
    return str(path)


@pytest.mark.parametrize(
    ("case", "expect"),
    [
        ("dtoa", "dtoa_sigma_m: must be ≤ 1000"),
        ("period", "pulse_period_s: must be ≥ 0.01"),
        ("no-vehicles", "vehicles: is empty"),
        ("a-directory", "is a directory"),
        ("stops", "--stops must be 1–200"),
        ("trials", "--trials must be 1–10,000,000"),
        ("operator", "--operator out of range"),
        ("operator-lon-lat", "km from the nearest team's centre (46.519000, 6.566800): LAT,LON swapped?"),
        ("port-0", "the port must be 1–65535"),
        ("op-id", "--op '../../x': an operation id is"),
    ],
)
def test_the_attack_rounds_bad_inputs_are_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str, expect: str
) -> None:
    """Issue 19 §9: each was a traceback (an overflow, a 74.5 GiB allocation, an IndexError, a hang, a
    silent port 1883, a wait for ever) on main (9581009)."""
    from aoa_rescue.cli import main

    trf = ROOT / "missions" / "single-trf.toml"
    argv = {
        "dtoa": [
            "run",
            _edited(tmp_path, "single-trf", "dtoa_sigma_m = 0.538", "dtoa_sigma_m = 1e308"),
            "--simulate",
        ],
        "period": [
            "run",
            _edited(tmp_path, "single-trf", "[simulation]", "[simulation]\npulse_period_s = 1e-9"),
            "--simulate",
        ],
        "no-vehicles": ["run", _no_vehicles(tmp_path), "--simulate"],
        "a-directory": ["run", str(tmp_path), "--simulate"],
        "stops": ["design", "--formation", "drf", "--stops", "100000", *BASE],
        "trials": ["design", "--formation", "drf", "--stops", "3", "--trials", "0", *BASE],
        "operator": ["console", str(trf), "--operator", "nan,nan"],
        "operator-lon-lat": ["console", str(trf), "--operator", "6.567,46.519"],  # GeoJSON's order
        "port-0": [
            "collect",
            str(trf),
            "--db",
            str(tmp_path / "c.db"),
            "--op",
            "x",
            "--broker",
            "mqtt://127.0.0.1:0",
        ],
        "op-id": [
            "collect",
            str(trf),
            "--db",
            str(tmp_path / "c.db"),
            "--op",
            "../../x",
            "--broker",
            "mqtt://127.0.0.1:1",
        ],
    }[case]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert expect in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def _no_vehicles(tmp_path: Path) -> str:
    text = (ROOT / "missions" / "single-drf.toml").read_text()
    start = text.index("vehicles = [")
    end = text.index("]\n", start) + 2
    path = tmp_path / "none.toml"
    path.write_text(text[:start] + "vehicles = []\n" + text[end:])
    return str(path)


def test_plan_mission_is_also_a_subcommand(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 21 §8: ``aoa-rescue plan-mission`` was an invalid choice (only the separate executable)."""
    from aoa_rescue.cli import main

    assert (
        main(["plan-mission", str(ROOT / "missions" / "single-drf.toml"), "--out", str(tmp_path), "--json"])
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    assert doc["scenario"] == "single-drf" and (tmp_path / "alpha-er1.plan").is_file()
