"""Issue 22, part 3: the configs and the sweep example ship with the package, are selectable
by name (``--config bev-realistic``), and ``bevhil config show NAME`` prints one to start
from. Run from an empty folder, as a pip user would (no ``configs/`` in sight)."""

from __future__ import annotations

import fnmatch
import tomllib
from pathlib import Path

import pytest

from bevhil.cli import install_systemd as inst
from bevhil.cli import main
from bevhil.config import load_config
from bevhil.config.shipped import CONFIG_NAMES, SHIPPED_DIR, SPEC_NAMES, shipped_path

REPO = Path(__file__).resolve().parents[2]
NAMES = CONFIG_NAMES + SPEC_NAMES


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture
def elsewhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize("name", NAMES)
def test_the_checkouts_configs_are_the_package_files(name):
    link = REPO / "configs" / f"{name}.toml"
    assert link.is_symlink(), f"configs/{name}.toml: expected a link to src/bevhil/data/configs/"
    assert link.resolve() == (SHIPPED_DIR / f"{name}.toml").resolve()


def test_package_data_includes_the_configs():
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    globs = pyproject["tool"]["setuptools"]["package-data"]["bevhil"]
    for name in NAMES:
        rel = f"data/configs/{name}.toml"
        assert any(fnmatch.fnmatch(rel, g) for g in globs), (rel, globs)


@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_check_config_by_name_from_an_empty_folder(capsys, elsewhere, name):
    rc, out, err = cli(capsys, "check-config", name)
    assert rc == 0, err
    assert out.startswith(f"OK: {name} ({SHIPPED_DIR / name}.toml): mapping ")
    assert load_config(name).source == str(SHIPPED_DIR / f"{name}.toml")


def test_a_file_of_that_name_wins(elsewhere):
    (elsewhere / "paper-2010").write_text("[vehicle]\nmass_kg = 1500.0\n")
    cfg = load_config("paper-2010")
    assert cfg.source == "paper-2010" and cfg.vehicle.mass_kg == 1500.0


def test_simulate_api_takes_a_name(elsewhere):
    import bevhil

    tr = bevhil.simulate("bev-realistic", "pulse-discharge", step_s=0.1, record_every_s=10.0)
    assert tr.config.source == str(SHIPPED_DIR / "bev-realistic.toml") and len(tr) > 1


def test_unknown_name_is_one_line(capsys, elsewhere):
    rc, out, err = cli(capsys, "simulate", "--config", "bev-realstic")
    assert (rc, out) == (2, "")
    assert err == ("error: bev-realstic: expected a TOML file or a shipped config "
                   "(paper-2010, bev-realistic), but got neither\n")


def test_a_missing_path_still_says_so(capsys, elsewhere):
    rc, _, err = cli(capsys, "check-config", "configs/bev-realistic.toml")
    assert rc == 2
    assert err == ("error: configs/bev-realistic.toml: expected a readable TOML file, but it "
                   "does not exist\n")


def test_config_list(capsys):
    rc, out, _ = cli(capsys, "config", "list")
    assert rc == 0
    lines = out.splitlines()
    assert [ln.split()[0] for ln in lines] == list(NAMES)
    assert lines[0].split(None, 2)[1:] == ["config", "the car of Seaman & McPhee (2010), as "
                                                     "the paper has it."]
    assert "sweep spec" in lines[2]


@pytest.mark.parametrize("name", NAMES)
def test_config_show_prints_the_file(capsys, name):
    rc, out, _ = cli(capsys, "config", "show", name)
    assert rc == 0 and out == (SHIPPED_DIR / f"{name}.toml").read_text()


def test_config_show_to_a_file_starts_your_own(capsys, elsewhere):
    rc, out, err = cli(capsys, "config", "show", "bev-realistic", "-o", "bench.toml")
    assert rc == 0 and out == "" and err == "wrote bench.toml (from bev-realistic.toml)\n"
    assert load_config("bench.toml").vehicle == load_config("bev-realistic").vehicle
    rc, out, err = cli(capsys, "config", "show", "bev-realistic", "--out", "bench.toml")
    assert (rc, out) == (2, "")
    assert err == ("error: --out bench.toml: expected a new file (your own config is never "
                   "overwritten), but it exists\n")


def test_config_show_unknown_name(capsys):
    rc, out, err = cli(capsys, "config", "show", "nope")
    assert (rc, out) == (2, "")
    assert err == ("error: config show nope: expected one of the shipped configs (paper-2010, "
                   "bev-realistic, sweep-example), but got 'nope'\n")


def test_sweep_takes_the_shipped_example_by_name(capsys, elsewhere):
    from bevhil.config.shipped import resolve_config_path
    from bevhil.sweep.spec import load_spec

    spec = load_spec(resolve_config_path("sweep-example", SPEC_NAMES, "sweep spec"))
    assert spec.size > 1 and spec.base.source == str(SHIPPED_DIR / "bev-realistic.toml")
    rc, out, err = cli(capsys, "sweep", "sweep-exampel")
    assert (rc, out) == (2, "")
    assert err == ("error: sweep-exampel: expected a TOML file or a shipped sweep spec "
                   "(sweep-example), but got neither\n")


def test_install_systemd_finds_the_shipped_example():
    shipped = SHIPPED_DIR / "bev-realistic.toml"
    assert shipped in inst.example_config_candidates() and shipped.is_file()
    assert shipped_path("bev-realistic.toml") == shipped
