"""bevhil install-systemd into a tmp_path prefix."""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
from pathlib import Path

import pytest

import bevhil
from bevhil.cli import SUBCOMMANDS
from bevhil.cli import install_systemd as inst
from bevhil.errors import ConfigError

SYSTEMD = Path(bevhil.__file__).resolve().parents[2] / "systemd"

EXPECTED = {
    "etc/systemd/system/bevhil@.service": "bevhil@.service",
    "etc/systemd/network/80-vcan0.netdev": "network/80-vcan0.netdev",
    "etc/systemd/network/80-vcan0.network": "network/80-vcan0.network",
    "etc/systemd/network/80-can0.network": "network/80-can0.network",
    "etc/sysusers.d/bevhil.conf": "sysusers.d/bevhil.conf",
    "etc/modules-load.d/bevhil.conf": "modules-load.d/bevhil.conf",
}


def parse(argv):
    ap = argparse.ArgumentParser()
    inst.add_parser(ap.add_subparsers())
    return ap.parse_args(["install-systemd", *argv])


@pytest.fixture
def venv(tmp_path):
    v = tmp_path / "venv"
    (v / "bin").mkdir(parents=True)
    exe = v / "bin" / "bevhil"
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    return v


@pytest.fixture
def example(tmp_path):
    cfg = tmp_path / "bev-realistic.toml"
    cfg.write_text('[vehicle]\nmass_kg = 1800.0\n')
    return cfg


def install(tmp_path, venv, example, *extra):
    prefix = tmp_path / "root"
    args = parse(["--prefix", str(prefix), "--venv", str(venv), "--example-config", str(example), *extra])
    return prefix, inst.run(args)


def test_registered_as_a_subcommand():
    assert SUBCOMMANDS["install-systemd"] == "install_systemd"


def test_installs_the_files_it_says(tmp_path, venv, example, capsys):
    prefix, rc = install(tmp_path, venv, example, "--config-name", "bench")
    assert rc == 0
    out = capsys.readouterr().out
    for rel, src in EXPECTED.items():
        dest = prefix / rel
        assert dest.read_bytes() == (SYSTEMD / src).read_bytes()
        assert f"installed      {dest} (from " in out
        assert oct(dest.stat().st_mode & 0o777) == "0o644"
    cfg = prefix / "etc/bevhil/bench.toml"
    assert cfg.read_bytes() == example.read_bytes()
    link = prefix / "usr/local/bin/bevhil"
    assert link.is_symlink() and Path(os.readlink(link)) == venv / "bin" / "bevhil"
    assert f"{link} -> {venv / 'bin' / 'bevhil'}" in out
    # nothing else was written
    written = sorted(str(p.relative_to(prefix)) for p in prefix.rglob("*") if p.is_file() or p.is_symlink())
    assert written == sorted([*EXPECTED, "etc/bevhil/bench.toml", "usr/local/bin/bevhil"])
    assert "systemd not reloaded" in out
    assert "systemctl enable --now bevhil@bench.service" in out


def test_second_run_is_idempotent_and_keeps_an_edited_config(tmp_path, venv, example, capsys):
    prefix, _ = install(tmp_path, venv, example)
    cfg = prefix / "etc/bevhil/bench.toml"
    cfg.write_text("# edited on the bench\n")
    capsys.readouterr()
    _, rc = install(tmp_path, venv, example)
    out = capsys.readouterr().out
    assert rc == 0
    assert cfg.read_text() == "# edited on the bench\n"
    assert f"kept existing  {cfg}" in out
    assert out.count("unchanged      ") == len(EXPECTED) + 1  # files + symlink


def test_interface_installs_a_dropin_for_the_instance(tmp_path, venv, example):
    prefix, _ = install(tmp_path, venv, example, "--config-name", "rig2", "--interface", "vcan0")
    dropin = prefix / "etc/systemd/system/bevhil@rig2.service.d/vcan0.conf"
    text = dropin.read_text()
    assert "BindsTo=sys-subsystem-net-devices-vcan0.device" in text
    assert 'BEVHIL_RUN_ARGS="--interface socketcan --channel vcan0"' in text
    assert "can0" not in text.replace("vcan0", "")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_installed_unit_verifies_with_the_installed_symlink(tmp_path, venv, example):
    # The installed unit and drop-in, with ExecStart pointed at the installed
    # /usr/local/bin/bevhil symlink under the prefix (which leads into the venv).
    prefix, _ = install(tmp_path, venv, example, "--interface", "can0")
    system = prefix / "etc/systemd/system"
    unit = system / "bevhil@.service"
    unit.write_text(unit.read_text().replace("=/usr/local/bin/bevhil ", f"={prefix}/usr/local/bin/bevhil "))
    proc = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(system / "bevhil@bench.service")],
        capture_output=True, text=True, cwd=system, timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert (proc.stdout + proc.stderr).strip() == ""


def test_dry_run_writes_nothing(tmp_path, venv, example, capsys):
    prefix, rc = install(tmp_path, venv, example, "--dry-run")
    assert rc == 0
    assert not prefix.exists()
    out = capsys.readouterr().out
    assert out.count("would install") == len(EXPECTED) + 2
    assert "dry run: nothing written" in out


def test_missing_example_config_is_a_clear_error(tmp_path, venv, monkeypatch):
    monkeypatch.setattr(inst, "example_config_candidates", lambda: [tmp_path / "nope" / "bev-realistic.toml"])
    args = parse(["--prefix", str(tmp_path / "root"), "--venv", str(venv)])
    with pytest.raises(ConfigError) as exc:
        inst.run(args)
    assert str(exc.value).startswith("example config: expected configs/bev-realistic.toml in the source checkout")
    assert "--example-config FILE" in str(exc.value)
    assert not (tmp_path / "root").exists()  # fails before writing anything


def test_finds_the_checkout_example_config_when_present(monkeypatch, tmp_path):
    cfg = tmp_path / "configs" / "bev-realistic.toml"
    cfg.parent.mkdir()
    cfg.write_text("")
    monkeypatch.setattr(inst, "example_config_candidates", lambda: [cfg, tmp_path / "other.toml"])
    assert inst.find_example_config() == cfg


def test_missing_venv_binary_is_a_clear_error(tmp_path, example):
    args = parse(["--prefix", str(tmp_path / "root"), "--venv", str(tmp_path / "novenv"),
                  "--example-config", str(example)])
    with pytest.raises(ConfigError) as exc:
        inst.run(args)
    assert str(exc.value) == (
        "--venv: expected a virtualenv with bin/bevhil (pip install bevhil into it), "
        f"but {tmp_path / 'novenv' / 'bin' / 'bevhil'} does not exist"
    )


@pytest.mark.parametrize("name", ["a/b", "", "-x", "x y", "a@b"])
def test_bad_config_name_is_rejected(tmp_path, venv, example, name):
    with pytest.raises(ConfigError) as exc:
        install(tmp_path, venv, example, f"--config-name={name}")
    assert str(exc.value) == (
        "--config-name: expected letters, digits, '_', '-' or '.' (a systemd instance name), "
        f"but got {name!r}"
    )


def test_reload_only_when_systemd_runs(tmp_path):
    assert not inst.systemd_running(tmp_path / "run" / "systemd" / "system")
    (tmp_path / "run" / "systemd" / "system").mkdir(parents=True)
    assert inst.systemd_running(tmp_path / "run" / "systemd" / "system")


def test_no_reload_flag(tmp_path, venv, example, capsys):
    install(tmp_path, venv, example, "--no-reload")
    assert "--no-reload: run `systemd-sysusers && systemctl daemon-reload` yourself" in capsys.readouterr().out


def test_unit_sources_fall_back_to_package_data(monkeypatch, tmp_path):
    data = Path(bevhil.__file__).resolve().parent / "data" / "systemd"
    monkeypatch.setattr(inst, "systemd_source_candidates", lambda: [tmp_path / "no-checkout", data])
    assert inst.find_systemd_source() == data
