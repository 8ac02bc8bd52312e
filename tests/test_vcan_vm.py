"""tools/vcan-vm without booting: its refusals are one line and exit code 2, its initramfs is
an archive an independent cpio reader lists, its module order puts dependencies first. (The
boot itself runs in .ci/run, which runs the vcan tests through it.)"""

from __future__ import annotations

import gzip
import importlib.machinery
import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "vcan-vm"


def _tool():
    loader = importlib.machinery.SourceFileLoader("vcan_vm", str(TOOL))
    spec = importlib.util.spec_from_loader("vcan_vm", loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def _run(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True,
                          timeout=60, env=env)


def test_no_command_is_refused():
    res = _run("--timeout", "5")
    assert res.returncode == 2
    assert "no command given" in res.stderr and "Traceback" not in res.stderr


def test_a_machine_without_apt_or_qemu_gets_one_line(tmp_path):
    """No apt-cache and no cached kernel (PATH empty): one line naming what is missing."""
    res = _run("--cache", str(tmp_path / "cache"), "--", "true", env={"PATH": str(tmp_path)})
    assert res.returncode == 2, res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith("vcan-vm: ") and "apt" in line


@pytest.mark.skipif(not shutil.which("busybox"), reason="no busybox here to read the archive")
def test_the_initramfs_archive_reads_back_with_busybox_cpio(tmp_path):
    tool = _tool()
    entries = [("bin", 0o040755, b""), ("bin/hello", 0o100755, b"#!/bin/sh\necho hi\n"),
               ("odd", 0o100644, b"x" * 5), ("empty", 0o100644, b"")]
    archive = tmp_path / "a.cpio"
    archive.write_bytes(tool._cpio(entries))
    listed = subprocess.run(["busybox", "cpio", "-t", "-F", str(archive)],
                            capture_output=True, text=True, check=True)
    assert listed.stdout.split() == [name for name, _, _ in entries]
    out = tmp_path / "x"
    out.mkdir()
    subprocess.run(["busybox", "cpio", "-i", "-d", "-F", str(archive)], cwd=out,
                   capture_output=True, check=True)
    assert (out / "bin" / "hello").read_bytes() == entries[1][2]
    assert (out / "odd").read_bytes() == b"xxxxx" and (out / "empty").read_bytes() == b""
    # concatenated gzip members, as the kernel takes them: both archives' files are there
    both = gzip.compress(tool._cpio(entries[:2])) + gzip.compress(tool._cpio(entries[2:]))
    assert gzip.decompress(both).count(b"TRAILER!!!") == 2


def test_modules_load_after_their_dependencies(tmp_path):
    """Fake .ko files carrying modinfo depends= strings, as the kernel's own do."""
    tool = _tool()
    deps = {"vcan": "", "can_raw": "can", "can": "", "9p": "9pnet,netfs,fscache",
            "9pnet": "", "netfs": "fscache", "fscache": "netfs_base", "netfs_base": "",
            "9pnet_virtio": "9pnet,virtio_ring,virtio", "virtio_ring": "", "virtio": "",
            "virtio_pci": "virtio_pci_modern_dev,virtio_ring,virtio",
            "virtio_pci_modern_dev": ""}
    files = {}
    for name, dep in deps.items():
        path = tmp_path / f"{name.replace('_raw', '-raw')}.ko"
        path.write_bytes(b"\x7fELF junk\0license=GPL\0depends=" + dep.encode() + b"\0name=x\0")
        files[name] = path
    order = [p.stem.replace("-", "_") for p in tool._load_order(files)]
    assert sorted(order) == sorted(deps)
    for name, dep in deps.items():
        for d in filter(None, dep.split(",")):
            assert order.index(d) < order.index(name), (d, name)
    del files["netfs_base"]
    with pytest.raises(tool.Refusal, match="netfs_base"):
        tool._load_order(files)
