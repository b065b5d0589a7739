"""scripts/provision-uml: the archive chain (signature, index, package checksums) against a
local mirror on loopback signed with a key made here, and the real kernels of this host.

The local mirror stands in for deb.debian.org (nothing may leave this machine in a
test); its packages are real .deb files built with dpkg-deb and its InRelease is
really signed (gpg) and really checked (gpgv). The real provisioning from Debian's
archive runs in ``make test`` itself (scripts/install-sysdeps) wherever Debian 12's
kernel cannot boot.
"""

from __future__ import annotations

import functools
import hashlib
import http.server
import lzma
import os
import shutil
import subprocess
import threading
from pathlib import Path

import pytest

from bevhil.vcan import provision
from bevhil.vcan.provision import ProvisionError

pytestmark = pytest.mark.skipif(
    not all(shutil.which(t) for t in ("gpg", "gpgv", "dpkg-deb", "patchelf")),
    reason="needs gpg, gpgv, dpkg-deb and patchelf (Debian: gnupg gpgv dpkg patchelf)",
)


def _deb(tmp: Path, name: str, version: str, files: dict[str, Path]) -> Path:
    root = tmp / f"build-{name}"
    (root / "DEBIAN").mkdir(parents=True)
    (root / "DEBIAN" / "control").write_text(
        f"Package: {name}\nVersion: {version}\nArchitecture: amd64\nMaintainer: t <t@t>\n"
        f"Description: test\n"
    )
    for rel, src in files.items():
        dst = root / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)
    out = tmp / f"{name}_{version}_amd64.deb"
    subprocess.run(["dpkg-deb", "--root-owner-group", "-b", str(root), str(out)], check=True, capture_output=True)
    return out


def _stanza(name: str, version: str, filename: str, data: bytes) -> str:
    return (
        f"Package: {name}\nVersion: {version}\nArchitecture: amd64\nDepends: libc6 (>= 2.38)\n"
        f"Filename: {filename}\nSize: {len(data)}\nSHA256: {hashlib.sha256(data).hexdigest()}\n"
        f"Description: x\n multi-line\n"
    )


class Mirror:
    """A Debian-shaped archive in a folder, served on 127.0.0.1, signed with a fresh key."""

    def __init__(self, tmp: Path) -> None:
        self.root = tmp / "mirror"
        self.gnupg = tmp / "gnupg"
        self.gnupg.mkdir(mode=0o700)
        self.keyring = tmp / "keyring.gpg"
        self._gpg("--quick-gen-key", "--passphrase", "", "bevhil test <t@bevhil>", "ed25519", "sign", "1d")
        with open(self.keyring, "wb") as out:
            subprocess.run(["gpg", "--homedir", str(self.gnupg), "--export"], check=True, stdout=out)
        self.debs: dict[str, Path] = {}

    def _gpg(self, *args: str) -> None:
        subprocess.run(["gpg", "--homedir", str(self.gnupg), "--batch", "--yes", *args], check=True,
                       capture_output=True)

    def publish(self, debs: dict[str, tuple[str, Path]], corrupt: str | None = None,
                index_sha: str | None = None) -> None:
        stanzas = []
        for name, (version, deb) in debs.items():
            rel = f"pool/main/{name[0]}/{name}/{deb.name}"
            dst = self.root / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            data = deb.read_bytes()
            stanzas.append(_stanza(name, version, rel, data))
            if name == corrupt:
                data = data[:-1] + bytes([data[-1] ^ 1])
            dst.write_bytes(data)
        index = lzma.compress(("\n".join(stanzas)).encode())
        dist = self.root / "dists" / "unstable"
        (dist / "main" / "binary-amd64").mkdir(parents=True, exist_ok=True)
        (dist / "main" / "binary-amd64" / "Packages.xz").write_bytes(index)
        sha = index_sha or hashlib.sha256(index).hexdigest()
        (dist / "Release").write_text(
            f"Suite: unstable\nSHA256:\n {'0' * 64} 1 main/binary-i386/Packages.xz\n"
            f" {sha} {len(index)} main/binary-amd64/Packages.xz\n"
        )
        self._gpg("--clearsign", "--output", str(dist / "InRelease"), str(dist / "Release"))

    def __enter__(self) -> str:
        handler = functools.partial(_QuietHandler, directory=str(self.root))
        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        return f"http://127.0.0.1:{self.server.server_address[1]}"

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def packages(tmp_path):
    """A user-mode-linux package holding a real ELF executable, and a libc6 with a loader."""
    elf = Path(shutil.which("true"))
    uml = _deb(tmp_path, "user-mode-linux", "7.2um1", {
        "usr/bin/linux.uml": elf,
        "usr/lib/uml/modules/7.2.7/kernel/drivers/net/can/vcan.ko": elf,
    })  # fmt: skip
    libc = _deb(tmp_path, "libc6", "2.43-7", {"usr/lib/x86_64-linux-gnu/ld-linux-x86-64.so.2": elf})
    return {"user-mode-linux": ("7.2um1", uml), "libc6": ("2.43-7", libc)}


def test_provision_checks_the_chain_and_patches_the_kernel(tmp_path, packages):
    mirror = Mirror(tmp_path)
    mirror.publish(packages)
    prefix = tmp_path / "prefix"
    with mirror as url:
        kernel = provision.provision(prefix, url, "unstable", mirror.keyring)
    version_dir = kernel.parents[2]
    assert version_dir.parent == prefix and version_dir.name.startswith("7.2um1-")
    interp = subprocess.run(["patchelf", "--print-interpreter", str(kernel)], capture_output=True, text=True,
                            check=True)
    assert interp.stdout.strip() == str(version_dir / "usr/lib/x86_64-linux-gnu/ld-linux-x86-64.so.2")
    rpath = subprocess.run(["patchelf", "--print-rpath", str(kernel)], capture_output=True, text=True, check=True)
    assert rpath.stdout.strip() == str(version_dir / "usr/lib/x86_64-linux-gnu")
    assert (version_dir / "usr/lib/uml/modules/7.2.7/kernel/drivers/net/can/vcan.ko").is_file()
    assert provision.modules_dir_for(kernel) == version_dir / "usr/lib/uml/modules"
    # Not yet the harness's choice: ensure() points current at it after a boot probe.
    assert provision.provisioned_kernel(prefix) is None
    provision._point_current(prefix, kernel)
    assert provision.provisioned_kernel(prefix) == prefix / "current" / "usr/bin/linux.uml"
    # A second run reuses it: the mirror is gone, nothing is downloaded but the index.
    # (iterdir's order is the file system's: compare sorted)
    assert sorted(p.name for p in prefix.iterdir() if not p.name.startswith(".")) == sorted(
        ["current", version_dir.name])


def test_a_corrupt_package_is_one_line_and_leaves_nothing(tmp_path, packages):
    mirror = Mirror(tmp_path)
    mirror.publish(packages, corrupt="libc6")
    prefix = tmp_path / "prefix"
    with mirror as url, pytest.raises(ProvisionError) as info:
        provision.provision(prefix, url, "unstable", mirror.keyring)
    message = str(info.value)
    assert message.startswith("pool/main/l/libc6/libc6_2.43-7_amd64.deb: expected SHA256 ")
    assert "(from the index), but got " in message and "\n" not in message
    assert sorted(p.name for p in prefix.iterdir()) == []  # no version folder, no staging left


def test_an_index_that_does_not_match_inrelease_is_refused(tmp_path, packages):
    mirror = Mirror(tmp_path)
    mirror.publish(packages, index_sha="ab" * 32)
    with mirror as url, pytest.raises(ProvisionError) as info:
        provision.provision(tmp_path / "p", url, "unstable", mirror.keyring)
    assert str(info.value).startswith(
        f"unstable/main/binary-amd64/Packages.xz: expected SHA256 {'ab' * 32} (from the index), but got "
    )


def test_a_release_signed_by_another_key_is_refused(tmp_path, packages):
    mirror = Mirror(tmp_path)
    mirror.publish(packages)
    with mirror as url, pytest.raises(ProvisionError) as info:
        provision.provision(tmp_path / "p", url, "unstable", provision.KEYRING)
    assert str(info.value).startswith(f"InRelease: expected a good signature from {provision.KEYRING}, but gpgv said: ")


def test_a_failed_download_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(provision, "_FETCH_TRIES", 1)
    mirror = Mirror(tmp_path)  # nothing published: 404
    with mirror as url, pytest.raises(ProvisionError) as info:
        provision.provision(tmp_path / "p", url, "unstable", mirror.keyring)
    assert str(info.value) == (f"download {url}/dists/unstable/InRelease: expected the file, but got "
                               "HTTP Error 404: File not found")


def test_the_cli_prints_one_error_line_and_exits_1(tmp_path, capsys):
    env_kernel = tmp_path / "linux.uml"
    env_kernel.write_text("#!/bin/sh\necho 'Kernel panic - not syncing: no'\nexit 134\n")
    env_kernel.chmod(0o755)
    old = os.environ.get("BEVHIL_LINUX_UML")
    os.environ["BEVHIL_LINUX_UML"] = str(env_kernel)
    try:
        rc = provision.main(["--check", "--prefix", str(tmp_path / "p")])
    finally:
        if old is None:
            del os.environ["BEVHIL_LINUX_UML"]
        else:
            os.environ["BEVHIL_LINUX_UML"] = old
    err = capsys.readouterr().err
    assert rc == 1
    assert err.count("\n") == 1 and err.startswith("provision-uml: error: $BEVHIL_LINUX_UML: expected a "
                                                   "kernel that boots, but ")


def test_parse_packages_takes_the_fields_and_names_what_is_missing():
    text = _stanza("libc6", "2.43-7", "pool/x.deb", b"abc") + "\n" + _stanza("other", "1", "pool/y.deb", b"")
    with pytest.raises(ProvisionError) as info:
        provision.parse_packages(text)
    assert str(info.value) == "Packages index: expected user-mode-linux, but not found"
    found = provision.parse_packages(text, ["libc6"])
    assert found["libc6"]["Filename"] == "pool/x.deb"
    assert found["libc6"]["Description"] == "x\nmulti-line"


# ---------------------------------------------------------------- this host's real kernels


def _has_amx() -> bool:
    with open("/proc/cpuinfo") as fh:
        return " amx_tile" in fh.read()


@pytest.mark.skipif(not Path("/usr/bin/linux.uml").exists(), reason="Debian's user-mode-linux is not installed")
def test_debians_kernel_on_this_cpu():
    """Debian 12's UML boots on CPUs without AMX; with AMX it dies, recognised in one line."""
    result = provision.probe("/usr/bin/linux.uml", timeout=60)
    if not _has_amx():
        assert result.ok, result.reason
        return
    if result.ok:  # a fixed host kernel or UML build: nothing to recognise
        pytest.skip("this host has AMX but Debian's UML boots here")
    assert "\n" not in result.reason
    assert "ptrace set fp regs failed" in result.reason
    assert "scripts/provision-uml" in result.reason
