"""tools/vcan/vcan-vm without booting: its refusals are one line and exit code 2, its initramfs is
an archive an independent cpio reader lists, its module order puts dependencies first. (The
boot itself runs in .ci/run, which runs the vcan tests through it.)"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import shutil
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
from support import REPO

TOOL = REPO / "tools" / "vcan" / "vcan-vm"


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
    archive.write_bytes(tool.cpio(entries))
    listed = subprocess.run(["busybox", "cpio", "-t", "-F", str(archive)],
                            capture_output=True, text=True, check=True)
    assert listed.stdout.split() == [name for name, _, _ in entries]
    out = tmp_path / "x"
    out.mkdir()
    subprocess.run(["busybox", "cpio", "-i", "-d", "-F", str(archive)], cwd=out,
                   capture_output=True, check=True)
    assert (out / "bin" / "hello").read_bytes() == entries[1][2]
    assert (out / "odd").read_bytes() == b"xxxxx" and (out / "empty").read_bytes() == b""


DEPS = {"vcan": "", "can_raw": "can", "can": "", "9p": "9pnet,netfs,fscache",
        "9pnet": "", "netfs": "fscache", "fscache": "netfs_base", "netfs_base": "",
        "9pnet_virtio": "9pnet,virtio_ring,virtio", "virtio_ring": "", "virtio": "",
        "virtio_pci": "virtio_pci_modern_dev,virtio_ring,virtio", "virtio_pci_modern_dev": ""}


def _fake_modules(directory: Path) -> dict[str, Path]:
    """Fake .ko files carrying modinfo depends= strings, as the kernel's own do."""
    directory.mkdir(parents=True, exist_ok=True)
    files = {}
    for name, dep in DEPS.items():
        path = directory / f"{name.replace('_raw', '-raw')}.ko"
        path.write_bytes(b"\x7fELF junk\0license=GPL\0depends=" + dep.encode() + b"\0name=x\0")
        files[name] = path
    return files


def _check_order(order: list[str]) -> None:
    assert sorted(order) == sorted(DEPS)
    for name, dep in DEPS.items():
        for d in filter(None, dep.split(",")):
            assert order.index(d) < order.index(name), (d, name)


def test_modules_load_after_their_dependencies(tmp_path):
    tool = _tool()
    files = _fake_modules(tmp_path)
    order = [p.stem.replace("-", "_") for p in tool.load_order(files)]
    _check_order(order)
    del files["netfs_base"]
    with pytest.raises(tool.Refusal, match="netfs_base"):
        tool.load_order(files)


def _gzip_members(data: bytes) -> list[bytes]:
    members = []
    while data:
        d = zlib.decompressobj(wbits=31)
        members.append(d.decompress(data))
        data = d.unused_data
    return members


@pytest.mark.skipif(not shutil.which("busybox"), reason="no busybox here to read the archive")
def test_the_initramfs_holds_init_the_modules_in_order_and_the_job(tmp_path):
    """The whole initramfs of a (fake) kernel: a first archive with busybox, /init and the
    modules in load order, cached; a second, per run, naming the job's directory."""
    tool = _tool()
    if b"ld-linux" in Path(shutil.which("busybox")).read_bytes()[:4096]:
        pytest.skip("busybox here is not static (busybox-static)")
    kernel = tmp_path / "kernel"
    _fake_modules(kernel / "lib" / "modules" / "6.1.0-test" / "kernel")
    job = tmp_path / "job"
    job.mkdir()
    initrd = tool.initramfs(tmp_path, "linux-image-test", kernel, job)
    assert (tmp_path / "linux-image-test.initramfs").exists()       # cached for the next run
    base, per_run = _gzip_members(initrd.read_bytes())
    names = {}
    for label, archive in (("base", base), ("job", per_run)):
        path = tmp_path / f"{label}.cpio"
        path.write_bytes(archive)
        names[label] = subprocess.run(["busybox", "cpio", "-t", "-F", str(path)],
                                      capture_output=True, text=True, check=True).stdout.split()
    assert {"init", "bin/busybox", "modules.order"} <= set(names["base"])
    assert names["job"] == ["job"]
    out = tmp_path / "x"
    out.mkdir()
    for label in ("base", "job"):
        subprocess.run(["busybox", "cpio", "-i", "-d", "-F", str(tmp_path / f"{label}.cpio")],
                       cwd=out, capture_output=True, check=True)
    assert (out / "job").read_text() == str(job)
    order = (out / "modules.order").read_text().split()
    _check_order([Path(n).stem.replace("-", "_") for n in order])
    assert all((out / "modules" / n).exists() for n in order)
