"""The host-side parts of the systemd guest that need no boot: the root's cache key, the
module copy, the job files. The boot itself is tested by the systemd group (tests/systemd)."""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

from bevhil.vcan import sdguest, sdroot

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def modules(tmp_path) -> Path:
    """A module tree laid out like the kernel package's: release/kernel/..., indexes."""
    rel = tmp_path / "modules" / "7.2.7"
    for part in ("kernel/net/can/can.ko", "kernel/drivers/net/can/vcan.ko",
                 "kernel/drivers/net/can/dev/can-dev.ko", "kernel/fs/ext4/ext4.ko"):
        (rel / part).parent.mkdir(parents=True, exist_ok=True)
        (rel / part).write_bytes(b"\x7fELF" + part.encode())
    for index in ("modules.dep", "modules.alias", "modules.dep.bin"):
        (rel / index).write_text(index)
    return tmp_path / "modules"


def test_root_key_names_every_input_and_changes_with_them(modules):
    spec = sdroot.RootSpec(checkout=ROOT, modules=modules)
    key = spec.key()
    assert key["releases"] == ["7.2.7"]
    # runtime dependencies and the build backend's, exactly as pyproject.toml has them
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    assert "numba>=0.59" in key["requirements"]
    assert key["requirements"] == [*pyproject["project"]["dependencies"],
                                   *pyproject["build-system"]["requires"]]
    assert any(r.startswith("setuptools>=") for r in key["requirements"])
    assert spec.digest() == sdroot.RootSpec(checkout=ROOT, modules=modules).digest()
    other = dataclasses.replace(spec, packages=(*spec.packages, "vim"))
    assert other.digest() != spec.digest()
    assert dataclasses.replace(spec, suite="trixie").digest() != spec.digest()


def test_root_key_without_modules_is_a_clear_error(tmp_path):
    spec = sdroot.RootSpec(checkout=ROOT, modules=tmp_path / "none")
    with pytest.raises(sdroot.SystemdRootError,
                       match=r"kernel modules: expected .*/none/<release>/kernel/, but found none"):
        spec.digest()


def test_copy_modules_takes_the_can_modules_and_the_indexes_only(modules, tmp_path):
    root = tmp_path / "root"
    sdroot.copy_modules(modules, ["7.2.7"], root)
    got = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    assert got == [
        "lib/modules/7.2.7/kernel/drivers/net/can/dev/can-dev.ko",
        "lib/modules/7.2.7/kernel/drivers/net/can/vcan.ko",
        "lib/modules/7.2.7/kernel/net/can/can.ko",
        "lib/modules/7.2.7/modules.alias",
        "lib/modules/7.2.7/modules.dep",
        "lib/modules/7.2.7/modules.dep.bin",
    ]


def test_job_files_unit_script_wants_link_and_tmpfs(tmp_path):
    upper = tmp_path / "upper"
    job = sdguest.write_job_files(upper, ["/usr/bin/python3", "it's.py", "/bevhil-job"],
                                  ("/tmp", "/var/lib/bevhil"))
    assert job == upper / "bevhil-job"
    unit = (upper / "etc/systemd/system/bevhil-job.service").read_text()
    assert "Type=oneshot" in unit and "ExecStart=/bin/sh /bevhil-job/run.sh" in unit
    assert "ExecStopPost=/bin/systemctl --no-block poweroff" in unit
    link = upper / "etc/systemd/system/multi-user.target.wants/bevhil-job.service"
    assert link.is_symlink() and str(link.readlink()) == "../bevhil-job.service"
    run = (job / "run.sh").read_text()
    assert run == ("exec /usr/bin/python3 'it'\"'\"'s.py' /bevhil-job > /bevhil-job/stdout "
                   "2> /bevhil-job/stderr\n")
    assert (upper / "etc/fstab").read_text() == ("tmpfs /tmp tmpfs mode=0755 0 0\n"
                                                 "tmpfs /var/lib/bevhil tmpfs mode=0755 0 0\n")
    assert (upper / "var/lib/bevhil").is_dir()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze missing")
def test_job_unit_passes_systemd_analyze_verify(tmp_path):
    upper = tmp_path / "upper"
    sdguest.write_job_files(upper, ["/bin/true"])
    unit = upper / "etc/systemd/system/bevhil-job.service"
    proc = subprocess.run(["systemd-analyze", "verify", "--man=no", str(unit)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
