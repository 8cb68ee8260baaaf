#!/usr/bin/env python3
"""Run a command inside a throw-away qemu VM that has real SocketCAN (vcan0).

One module because it is a stand-alone script: run with any python3, before the project
is installed and without its dependencies, it cannot import helpers of its own.

Why
---
The development and CI machines of rtcore run a kernel without SocketCAN
(``socket.socket(socket.AF_CAN, ...)`` fails with errno 97) and without KVM. python-can's
in-process ``virtual`` bus covers most tests, but the real path -- ``socketcan`` on
``vcan0``, daemons as separate processes, ``can.logger`` capturing the traffic -- needs a
kernel with can, can-raw and vcan (and can-bcm, the kernel's cyclic sender that python-can's
``send_periodic`` uses on socketcan). Debian's kernel package ships those as modules, and qemu
with TCG (pure emulation) boots that kernel in a few seconds.

What it does
------------
1. Makes sure the Debian packages it needs are installed (``dpkg -s`` first; only missing
   ones are installed, with ``apt-get install -y --no-install-recommends``, and it says so):
   qemu-system-x86, linux-image-amd64, busybox-static (plus zstd, only if the kernel's
   modules are zstd-compressed and python's zstandard is missing).
2. Builds an initramfs (cached in ``tools/vm/cache/<kernel version>/``, rebuilt when the
   kernel, busybox, ``init.sh`` or this file's module list change) with busybox-static,
   ``tools/vm/init.sh`` as ``/init`` and the modules can, can-raw, can-bcm, vcan, 9p, 9pnet,
   9pnet_virtio, virtio, virtio_ring, virtio_pci and their dependencies (resolved from the
   kernel's modules.dep, decompressed on the host so that busybox insmod can load them).
3. Boots the kernel with ``qemu-system-x86_64 -accel tcg -nographic -no-reboot -nic none``
   (no network device at all), console on the serial port, which streams to this
   process's stdout.
4. In the guest, /init loads the modules, mounts the host's ``/`` read-only over virtio-9p
   (tag ``hostroot``) and a writable per-run share (a host temp dir, tag ``results``),
   sets up a chroot of the host root with proc, sys, dev, dev/pts, dev/shm and tmpfs on
   /tmp, /run and /var/tmp (``HOME`` is ``/tmp/home``, a tmpfs), creates ``vcan0`` and
   runs COMMAND in that chroot, in the current working directory, with a clean
   environment (see below). COMMAND's stdout and stderr go to the serial console; its exit
   status is written to the results share; then the VM powers off.
5. Prints the boot time and returns COMMAND's exit status.

The guest sees the host file system as it is, read-only: the project's virtualenv, the
checkout and the system python all work unchanged. Anything COMMAND writes must go to a
tmpfs (/tmp, /run, /var/tmp, /dev/shm, $HOME), to ``$RTCORE_VM_RESULTS`` (the per-run
share, copied to ``--results-dir`` if given) or to a host directory passed with ``--rw``.
In particular, the working directory is visible only if it is not under the host's /tmp
(the guest's /tmp is a fresh tmpfs).

Usage
-----
::

    python3 tools/vm/run_in_vm.py [options] -- COMMAND [ARG...]

    # e.g.
    python3 tools/vm/run_in_vm.py -- .venv/bin/python -c 'import socket; socket.AF_CAN'
    python3 tools/vm/run_in_vm.py --timeout 900 --rw out -- .venv/bin/pytest -m vm tests/vm
    python3 tools/vm/run_in_vm.py --prepare      # only install packages + build initramfs

Environment of COMMAND: PATH, PYTHONPATH, VIRTUAL_ENV, CI, LANG, LC_ALL, TZ, every
``RTCORE_*`` and every ``CAN_*`` variable (python-can's configuration) are copied from this
process if set; ``HOME=/tmp/home``, ``TMPDIR=/tmp``, ``PYTHONDONTWRITEBYTECODE=1``,
``RTCORE_IN_VM=1`` and ``RTCORE_VM_RESULTS=/run/rtcore-vm`` are set; ``--env K=V`` sets
(or ``--env K`` copies) any other.

Exit status: COMMAND's exit status, or
    121  prerequisites unavailable (packages cannot be installed, no usable kernel/qemu),
    124  timeout (qemu was killed),
    125  the VM failed (boot or /init failure: no exit status came back).
Each of these comes with a message on stderr starting with ``run_in_vm:``.

Environment of the runner: ``RTCORE_VM_KERNEL`` picks a kernel version (as in
/lib/modules) like ``--kernel``; ``RTCORE_VM_NO_INSTALL=1`` is ``--no-install``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gzip
import hashlib
import lzma
import os
import re
import shlex
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from pathlib import Path

HERE = Path(__file__).resolve().parent
CACHE_DIR = HERE / "cache"
INIT_SCRIPT = HERE / "init.sh"

EXIT_UNAVAILABLE = 121
EXIT_TIMEOUT = 124
EXIT_VM_FAILURE = 125

PACKAGES = ["qemu-system-x86", "linux-image-amd64", "busybox-static"]
QEMU = "qemu-system-x86_64"
BUSYBOX_CANDIDATES = ["/bin/busybox", "/usr/bin/busybox"]

# Modules /init loads (dependencies are added from modules.dep).
MODULES = [
    "virtio",
    "virtio_ring",
    "virtio_pci",
    "9pnet",
    "9pnet_virtio",
    "9p",
    "can",
    "can_raw",
    "can_bcm",  # the broadcast manager: python-can's send_periodic on socketcan (canopen's SYNC)
    "vcan",
]
# Bump to invalidate every cached initramfs (layout changes).
CACHE_FORMAT = "1"

PASS_ENV = ["PATH", "PYTHONPATH", "VIRTUAL_ENV", "CI", "LANG", "LC_ALL", "TZ"]
PASS_ENV_PREFIXES = ("RTCORE_", "CAN_")
GUEST_RESULTS = "/run/rtcore-vm"
GUEST_HOME = "/tmp/home"
# Host paths the guest covers with fresh file systems: the host's files there are invisible.
SHADOWED = ("/tmp", "/run", "/var/tmp", "/dev", "/proc", "/sys")

READY_RE = re.compile(rb"@@RTCORE-VM-READY ([0-9.]+)@@")
DONE_RE = re.compile(rb"@@RTCORE-VM-DONE ([0-9]+)@@")
# Firmware noise on the serial line before the kernel's console: SeaBIOS's banner, its
# "Booting from ROM.." (no newline) and the escapes that reset and clear the terminal.
BOOT_NOISE_RE = re.compile(
    rb"\x1b(?:\[[0-9;?]*[A-Za-z]|c)|SeaBIOS \(version [^\n]*\n|Booting from ROM\.*"
)
CRLF_RE = re.compile(rb"\r+\n")
POWEROFF_RE = re.compile(rb"^\[ *[0-9.]+\] reboot: Power down")


class Unavailable(Exception):
    """A prerequisite (package, kernel, qemu) cannot be had on this machine."""


def say(msg: str) -> None:
    print(f"[run_in_vm] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- packages


def dpkg_installed(pkg: str) -> bool:
    try:
        r = subprocess.run(
            ["dpkg-query", "-W", "-f=${db:Status-Status}", pkg],
            check=False,
            capture_output=True,
            text=True,
        )
    except FileNotFoundError:
        return False
    return r.returncode == 0 and r.stdout.strip() == "installed"


def apt_install(pkgs: list[str]) -> None:
    if shutil.which("apt-get") is None:
        raise Unavailable(f"missing packages {' '.join(pkgs)} and no apt-get to install them")
    if os.geteuid() != 0:
        raise Unavailable(
            f"missing packages {' '.join(pkgs)}; install them as root: "
            f"apt-get install -y --no-install-recommends {' '.join(pkgs)}"
        )
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    cmd = ["apt-get", "install", "-y", "--no-install-recommends", *pkgs]
    for attempt in (1, 2):
        say("installing: " + " ".join(cmd))
        r = subprocess.run(cmd, check=False, env=env, stdout=sys.stderr, stderr=sys.stderr)
        if r.returncode == 0:
            return
        if attempt == 1:
            # Most often: empty or stale package lists.
            say("apt-get install failed; running apt-get update and retrying")
            subprocess.run(
                ["apt-get", "update"], check=False, env=env, stdout=sys.stderr, stderr=sys.stderr
            )
    raise Unavailable(f"apt-get install {' '.join(pkgs)} failed")


def ensure_packages(pkgs: list[str], install: bool) -> None:
    missing = [p for p in pkgs if not dpkg_installed(p)]
    if not missing:
        return
    if not install:
        raise Unavailable(f"missing packages (and --no-install): {' '.join(missing)}")
    apt_install(missing)
    still = [p for p in missing if not dpkg_installed(p)]
    if still:
        raise Unavailable(f"packages still not installed: {' '.join(still)}")


# --------------------------------------------------------------------------- kernel


def _version_key(v: str) -> list:
    return [int(x) if x.isdigit() else x for x in re.split(r"(\d+)", v)]


def _mod_name(path: str) -> str:
    base = path.rsplit("/", 1)[-1]
    base = re.sub(r"\.ko(\.(xz|zst|gz))?$", "", base)
    return base.replace("-", "_")


@dataclasses.dataclass
class Kernel:
    version: str
    image: Path
    moddir: Path
    deps: dict[str, list[str]]  # module path (relative) -> dependency paths
    by_name: dict[str, str]  # normalised module name -> path
    builtin: set[str]  # normalised names of built-in modules
    boot_image: Path | None = None  # what qemu -kernel gets: image or an extracted vmlinux

    @classmethod
    def load(cls, version: str) -> Kernel:
        moddir = Path("/lib/modules") / version
        image = Path("/boot") / f"vmlinuz-{version}"
        depfile = moddir / "modules.dep"
        if not image.is_file() or not depfile.is_file():
            raise Unavailable(f"kernel {version}: need {image} and {depfile}")
        deps: dict[str, list[str]] = {}
        by_name: dict[str, str] = {}
        for line in depfile.read_text().splitlines():
            if ":" not in line:
                continue
            mod, rest = line.split(":", 1)
            deps[mod] = rest.split()
            by_name[_mod_name(mod)] = mod
        builtin: set[str] = set()
        bfile = moddir / "modules.builtin"
        if bfile.is_file():
            builtin = {_mod_name(x) for x in bfile.read_text().split()}
        return cls(version, image, moddir, deps, by_name, builtin)

    def load_order(self, names: list[str]) -> list[str]:
        """Module paths to insmod, dependencies first; built-in modules are skipped."""
        order: list[str] = []
        seen: set[str] = set()

        def visit(path: str) -> None:
            if path in seen:
                return
            seen.add(path)
            for dep in self.deps.get(path, []):
                visit(dep)
            order.append(path)

        for name in names:
            n = name.replace("-", "_")
            if n in self.by_name:
                visit(self.by_name[n])
            elif n not in self.builtin:
                raise Unavailable(f"kernel {self.version} has no module {name}")
        return order


def find_kernel(wanted: str | None) -> Kernel:
    if wanted:
        return Kernel.load(wanted)
    candidates = []
    for image in Path("/boot").glob("vmlinuz-*"):
        version = image.name[len("vmlinuz-") :]
        if (Path("/lib/modules") / version / "modules.dep").is_file():
            candidates.append(version)
    errors = []
    for version in sorted(candidates, key=_version_key, reverse=True):
        try:
            k = Kernel.load(version)
            k.load_order(MODULES)
            return k
        except Unavailable as e:
            errors.append(str(e))
    detail = ("; ".join(errors)) if errors else "no /boot/vmlinuz-* with /lib/modules/*"
    raise Unavailable(f"no usable kernel ({detail})")


def compression_packages(paths: list[str]) -> list[str]:
    pkgs = []
    if any(p.endswith(".zst") for p in paths) and shutil.which("zstd") is None:
        pkgs.append("zstd")
    return pkgs


def _zstd_decompress(data: bytes) -> bytes:
    try:
        import zstandard  # type: ignore[import-not-found]

        return zstandard.ZstdDecompressor().decompressobj().decompress(data)
    except ImportError:
        pass
    zstd = shutil.which("zstd")
    if zstd is None:
        raise Unavailable("zstd-compressed data and no zstd to decompress it")
    r = subprocess.run([zstd, "-dc"], check=False, input=data, capture_output=True)
    if not r.stdout:
        raise ValueError("zstd: " + r.stderr.decode(errors="replace"))
    return r.stdout


def read_module(path: Path) -> bytes:
    name = path.name
    if name.endswith(".ko"):
        return path.read_bytes()
    if name.endswith(".xz"):
        return lzma.decompress(path.read_bytes())
    if name.endswith(".gz"):
        return gzip.decompress(path.read_bytes())
    if name.endswith(".zst"):
        return _zstd_decompress(path.read_bytes())
    raise Unavailable(f"unknown module compression: {path}")


# --------------------------------------------------------------------------- initramfs


class Cpio:
    """A minimal writer of the "newc" cpio format the kernel unpacks as initramfs."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.ino = 1
        self.dirs: set[str] = set()

    def _entry(self, name: str, mode: int, data: bytes = b"", rdev: tuple[int, int] = (0, 0)):
        namez = name.encode() + b"\0"
        fields = [
            self.ino, mode, 0, 0, 1, 0, len(data), 0, 0, rdev[0], rdev[1], len(namez), 0,
        ]  # fmt: skip
        self.ino += 1
        hdr = b"070701" + b"".join(b"%08x" % f for f in fields)
        self.parts.append(hdr + namez + b"\0" * (-(len(hdr) + len(namez)) % 4))
        self.parts.append(data + b"\0" * (-len(data) % 4))

    def mkdir(self, name: str) -> None:
        name = name.strip("/")
        if not name or name in self.dirs:
            return
        parent = name.rpartition("/")[0]
        if parent:
            self.mkdir(parent)
        self.dirs.add(name)
        self._entry(name, stat.S_IFDIR | 0o755)

    def file(self, name: str, data: bytes, mode: int = 0o644) -> None:
        name = name.strip("/")
        self.mkdir(name.rpartition("/")[0])
        self._entry(name, stat.S_IFREG | mode, data)

    def chardev(self, name: str, major: int, minor: int, mode: int = 0o600) -> None:
        name = name.strip("/")
        self.mkdir(name.rpartition("/")[0])
        self._entry(name, stat.S_IFCHR | mode, rdev=(major, minor))

    def finish(self) -> bytes:
        self._entry("TRAILER!!!", 0)
        out = b"".join(self.parts)
        return out + b"\0" * (-len(out) % 512)


def is_static_elf(path: Path) -> bool:
    """True for a 64-bit little-endian ELF file without a PT_INTERP (dynamic loader)."""
    with path.open("rb") as f:
        head = f.read(64)
        if head[:6] != b"\x7fELF\x02\x01":
            return False
        phoff = int.from_bytes(head[32:40], "little")
        phentsize = int.from_bytes(head[54:56], "little")
        phnum = int.from_bytes(head[56:58], "little")
        f.seek(phoff)
        table = f.read(phentsize * phnum)
    return all(
        int.from_bytes(table[i * phentsize : i * phentsize + 4], "little") != 3  # PT_INTERP
        for i in range(phnum)
    )


def find_busybox() -> Path:
    for c in BUSYBOX_CANDIDATES:
        p = Path(c)
        if p.is_file() and is_static_elf(p):
            return p
    raise Unavailable("no static busybox (package busybox-static) found")


def build_initramfs(kernel: Kernel, rebuild: bool) -> Path:
    busybox = find_busybox()
    order = kernel.load_order(MODULES)
    init = INIT_SCRIPT.read_bytes()
    bb = busybox.stat()
    key = hashlib.sha256(
        "\n".join([CACHE_FORMAT, kernel.version, *order, f"{bb.st_size}:{bb.st_mtime_ns}"]).encode()
        + init
    ).hexdigest()[:16]
    outdir = CACHE_DIR / kernel.version
    out = outdir / f"initramfs-{key}.cpio"
    if out.is_file() and not rebuild:
        return out
    say(f"building initramfs for kernel {kernel.version} -> {out.relative_to(HERE.parent.parent)}")
    cpio = Cpio()
    for d in ("bin", "sbin", "usr/bin", "usr/sbin", "proc", "sys", "dev", "host", "results",
              "tmp"):  # fmt: skip
        cpio.mkdir(d)
    cpio.chardev("dev/console", 5, 1)
    cpio.chardev("dev/null", 1, 3, 0o666)
    cpio.file("bin/busybox", busybox.read_bytes(), 0o755)
    cpio.file("init", init, 0o755)
    names = []
    for rel in order:
        # busybox insmod reads .ko, .ko.gz and .ko.xz but not .ko.zst: always decompress.
        dst = re.sub(r"\.(xz|zst|gz)$", "", rel)
        cpio.file(f"lib/modules/{dst}", read_module(kernel.moddir / rel))
        names.append(dst)
    compressed = sum(rel != dst for rel, dst in zip(order, names))
    say(f"  modules (load order): {' '.join(_mod_name(n) for n in names)}"
        + (f"; {compressed} decompressed" if compressed else ""))  # fmt: skip
    cpio.file("modules.load", ("\n".join(names) + "\n").encode())
    outdir.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".tmp{os.getpid()}")
    tmp.write_bytes(cpio.finish())
    os.replace(tmp, out)
    for old in outdir.glob("initramfs-*.cpio"):
        if old != out:
            old.unlink(missing_ok=True)
    return out


PVH_NOTE_RE = re.compile(rb"\x04\x00\x00\x00[\x04\x08]\x00\x00\x00\x12\x00\x00\x00Xen\x00")


def extract_vmlinux(kernel: Kernel) -> Path | None:
    """The uncompressed ELF kernel out of the bzImage, if it can be booted directly (PVH).

    qemu boots an ELF vmlinux that carries a Xen PVH entry note straight into 32-bit
    protected mode: no real-mode BIOS set-up and, above all, no in-guest decompression of
    the xz-compressed bzImage, which costs seconds under TCG. Cached next to the initramfs.
    """
    st = kernel.image.stat()
    key = hashlib.sha256(f"{kernel.version}:{st.st_size}:{st.st_mtime_ns}".encode()).hexdigest()
    out = CACHE_DIR / kernel.version / f"vmlinux-{key[:16]}"
    if out.is_file():
        return out
    data = kernel.image.read_bytes()
    elf = None
    for magic, decomp in (
        (b"\xfd7zXZ\x00", lambda b: lzma.LZMADecompressor().decompress(b)),
        (b"\x1f\x8b\x08", lambda b: zlib.decompressobj(31).decompress(b)),
        (b"\x28\xb5\x2f\xfd", _zstd_decompress),
    ):
        at = data.find(magic)
        while at >= 0 and elf is None:
            # Not every match is a stream start: on a decoding error, look further.
            with contextlib.suppress(Exception):
                candidate = decomp(data[at:])
                if candidate[:4] == b"\x7fELF":
                    elf = candidate
            at = data.find(magic, at + 1)
        if elf is not None:
            break
    if elf is None or not PVH_NOTE_RE.search(elf):
        say(f"kernel {kernel.version}: no PVH-bootable vmlinux inside; booting the bzImage")
        return None
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".tmp{os.getpid()}")
    tmp.write_bytes(elf)
    os.replace(tmp, out)
    for old in out.parent.glob("vmlinux-*"):
        if old != out:
            old.unlink(missing_ok=True)
    say(f"extracted {out.relative_to(HERE.parent.parent)} from {kernel.image} (PVH boot)")
    return out


def prepare(args: argparse.Namespace) -> tuple[Kernel, Path, str]:
    ensure_packages(PACKAGES, install=not args.no_install)
    kernel = find_kernel(args.kernel)
    extra = compression_packages(kernel.load_order(MODULES))
    if extra:
        ensure_packages(extra, install=not args.no_install)
    qemu = shutil.which(QEMU)
    if qemu is None:
        raise Unavailable(f"{QEMU} not found although qemu-system-x86 is installed")
    initramfs = build_initramfs(kernel, args.rebuild)
    kernel.boot_image = kernel.image
    if not args.bzimage:
        kernel.boot_image = extract_vmlinux(kernel) or kernel.image
    return kernel, initramfs, qemu


# --------------------------------------------------------------------------- job


def guest_env(extra: list[str]) -> dict[str, str]:
    env = {k: os.environ[k] for k in PASS_ENV if k in os.environ}
    env.update({k: v for k, v in os.environ.items() if k.startswith(PASS_ENV_PREFIXES)})
    env.setdefault("PATH", "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin")
    env.update(
        HOME=GUEST_HOME,
        TMPDIR="/tmp",
        USER="root",
        LOGNAME="root",
        TERM="dumb",
        PYTHONDONTWRITEBYTECODE="1",
        PYTHONUNBUFFERED="1",
        RTCORE_IN_VM="1",
        RTCORE_VM_RESULTS=GUEST_RESULTS,
    )
    for item in extra:
        if "=" in item:
            k, v = item.split("=", 1)
            env[k] = v
        elif item in os.environ:
            env[item] = os.environ[item]
        else:
            env.pop(item, None)
    return env


def write_job(results: Path, args: argparse.Namespace, rw: list[tuple[str, str]]) -> None:
    q = shlex.quote
    cwd = os.getcwd()
    env = guest_env(args.env)
    conf = [
        "# generated by run_in_vm.py, sourced by /init",
        f"VM_VCAN={q(' '.join(args.vcan))}",
        f"VM_IP_TOOL={q(args.ip_tool)}",
    ]
    conf += [f"rw_share {q(tag)} {q(path)}" for tag, path in rw]
    conf += [f"tmpfs_at {q(p)}" for p in args.tmpfs]
    (results / "vm.conf").write_text("\n".join(conf) + "\n")
    envs = " ".join(q(f"{k}={v}") for k, v in sorted(env.items()))
    job = f"""#!/bin/sh
# generated by run_in_vm.py, run by /init inside the chroot of the host root
if ! cd {q(cwd)} 2>/dev/null; then
    echo "run_in_vm: working directory {q(cwd)} is not visible in the guest; using /" >&2
    cd /
fi
mkdir -p {q(env["HOME"])}
exec /usr/bin/env -i {envs} /bin/sh -c 'exec "$@"' rtcore-vm-job {shlex.join(args.command)}
"""
    (results / "job.sh").write_text(job)


# --------------------------------------------------------------------------- qemu


class ConsolePump(threading.Thread):
    """Copies the serial console to our stdout, hiding and recording the protocol markers.

    Until the guest is ready, output is passed line by line with the firmware's banner and
    terminal escapes (SeaBIOS clears the screen) removed; after that, partial lines are
    shown at once so that progress output (pytest's dots) is live.
    """

    def __init__(self, stream, sink, t0: float, verbose: bool) -> None:
        super().__init__(daemon=True)
        self.stream = stream
        self.sink = sink
        self.t0 = t0
        self.verbose = verbose
        self.ready_at: float | None = None
        self.guest_uptime: float | None = None
        self.done_at: float | None = None
        self.done_status: int | None = None

    def _line(self, line: bytes) -> bytes:
        m = READY_RE.search(line)
        if m:
            self.ready_at = time.monotonic()
            self.guest_uptime = float(m.group(1))
            say(
                f"guest booted in {self.ready_at - self.t0:.2f}s "
                f"(guest kernel uptime {self.guest_uptime:.2f}s); running the command"
            )
            return BOOT_NOISE_RE.sub(b"", line[: m.start()])
        m = DONE_RE.search(line)
        if m:
            self.done_at = time.monotonic()
            self.done_status = int(m.group(1))
            return line[: m.start()]
        if self.ready_at is None and not self.verbose:
            line = BOOT_NOISE_RE.sub(b"", line)
        if self.done_at is not None and not self.verbose and POWEROFF_RE.match(line):
            return b""
        return line

    def run(self) -> None:
        buf = b""
        read = getattr(self.stream, "read1", self.stream.read)
        while True:
            chunk = read(65536)
            if not chunk:
                break
            buf = CRLF_RE.sub(b"\n", buf + chunk)
            lines = buf.split(b"\n")
            buf = lines.pop()
            out = b"".join(self._line(ln + b"\n") for ln in lines)
            # Show a partial line at once (progress dots) once the command runs, unless it
            # may be (the start of) a marker or the first half of a "\r\n".
            if buf and self.ready_at is not None and self.done_at is None and b"@" not in buf:
                stripped = buf.rstrip(b"\r")
                out += stripped
                buf = buf[len(stripped) :]
            self._emit(out)
        self._emit(self._line(buf) if buf else b"")

    def _emit(self, out: bytes) -> None:
        if out:
            self.sink.write(out)
            self.sink.flush()


def qemu_command(qemu: str, kernel: Kernel, initramfs: Path, results: Path,
                 rw: list[tuple[str, str]], args: argparse.Namespace) -> list[str]:  # fmt: skip
    append = [
        "console=ttyS0",
        "rdinit=/init",
        "panic=-1",
        "oops=panic",
        "mitigations=off",
        "tsc=reliable",
        "no_timer_check",
        "i8042.noaux",
        "i8042.nomux",
        "i8042.nopnp",
        "i8042.dumbkbd",
        "random.trust_cpu=on",
        "lpj=4000000",  # skip the delay-loop calibration (~0.5 s per CPU under TCG)
    ]
    if not args.verbose:
        append += ["quiet", "loglevel=3"]
    cmd = [
        qemu,
        "-accel", "tcg",
        "-machine", "q35",
        "-cpu", "max",
        "-smp", str(args.cpus),
        "-m", str(args.memory),
        "-nographic",
        "-vga", "none",
        "-no-reboot",
        "-nic", "none",
        "-no-user-config",
        "-kernel", str(kernel.boot_image or kernel.image),
        "-initrd", str(initramfs),
        "-append", " ".join(append),
        "-virtfs",
        "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap",
        "-virtfs", f"local,path={results},mount_tag=results,security_model=none",
    ]  # fmt: skip
    for tag, path in rw:
        cmd += ["-virtfs", f"local,path={path},mount_tag={tag},security_model=none,multidevs=remap"]
    for a in args.qemu_arg:
        cmd += shlex.split(a)
    return cmd


def _pdeathsig():
    """A preexec_fn that makes the qemu child get SIGKILL if this runner dies (even by
    SIGKILL), so that no orphaned VM keeps running. libc is looked up before the fork."""
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError, ImportError):
        return None  # best effort; the timeout still applies

    def set_pdeathsig() -> None:
        prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    return set_pdeathsig


def run_vm(args: argparse.Namespace) -> int:
    try:
        kernel, initramfs, qemu = prepare(args)
    except Unavailable as e:
        print(f"run_in_vm: VM unavailable: {e}", file=sys.stderr)
        return EXIT_UNAVAILABLE
    if args.prepare:
        say(f"ready: kernel {kernel.version}, initramfs {initramfs}, {qemu}")
        return 0

    rw = []
    for i, p in enumerate(args.rw):
        path = os.path.abspath(p)
        if not os.path.isdir(path):
            print(f"run_in_vm: --rw {p}: not a directory", file=sys.stderr)
            return 2
        rw.append((f"rw{i}", path))

    cwd = os.getcwd()
    shadow = next((d for d in SHADOWED if cwd == d or cwd.startswith(d + "/")), None)
    if shadow and not any(cwd == p or cwd.startswith(p + "/") for _, p in rw):
        # A checkout under /tmp (CI clones anywhere) would vanish under the guest's fresh
        # /tmp: share it at the same path, as --rw would.
        say(f"the working directory {cwd} is under {shadow}, a fresh file system in the guest: "
            f"sharing it")
        rw.append((f"rw{len(rw)}", cwd))

    with tempfile.TemporaryDirectory(prefix="rtcore-vm-") as tmp:
        results = Path(tmp)
        write_job(results, args, rw)
        cmd = qemu_command(qemu, kernel, initramfs, results, rw, args)
        say(f"kernel {kernel.version}; {args.cpus} vCPU, {args.memory} MB, TCG; "
            f"command: {shlex.join(args.command)}")  # fmt: skip
        if args.verbose:
            say("qemu: " + shlex.join(cmd))
        t0 = time.monotonic()
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            # One prctl() call in the child, before any thread of ours exists.
            preexec_fn=_pdeathsig(),  # noqa: PLW1509
        )
        pump = ConsolePump(proc.stdout, sys.stdout.buffer, t0, args.verbose)
        pump.start()
        timed_out = interrupted = False
        try:
            proc.wait(timeout=args.timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
        except KeyboardInterrupt:
            interrupted = True
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        pump.join(timeout=5)
        t_end = time.monotonic()

        status_file = results / "exit_status"
        error_file = results / "vm_error"
        if args.results_dir:
            dest = Path(args.results_dir)
            dest.mkdir(parents=True, exist_ok=True)
            for f in results.iterdir():
                if f.name not in ("vm.conf", "job.sh", "exit_status"):
                    if f.is_dir():
                        shutil.copytree(f, dest / f.name, dirs_exist_ok=True)
                    else:
                        shutil.copy2(f, dest / f.name)

        if interrupted:
            print("run_in_vm: interrupted; qemu killed", file=sys.stderr)
            return 130
        status = None
        if status_file.is_file():
            status = int(status_file.read_text().strip() or EXIT_VM_FAILURE)
        elif pump.done_status is not None:
            status = pump.done_status  # seen on the console; the share lost it
        if timed_out and status is None:
            where = "while booting" if pump.ready_at is None else "while the command ran"
            print(f"run_in_vm: TIMEOUT after {args.timeout:g}s {where}; qemu killed",
                  file=sys.stderr)  # fmt: skip
            return EXIT_TIMEOUT
        if status is not None:
            if timed_out:
                say("the command had finished, but the VM did not power off in time")
            run_s = (pump.done_at or t_end) - (pump.ready_at or t0)
            boot = f"{pump.ready_at - t0:.2f}s" if pump.ready_at else "?"
            say(f"command exited with status {status}; boot {boot}, command {run_s:.2f}s, "
                f"total {t_end - t0:.2f}s")  # fmt: skip
            return status
        why = error_file.read_text().strip() if error_file.is_file() else None
        if why is None:
            why = (f"qemu exited with status {proc.returncode}" if pump.ready_at is None
                   else "the guest stopped before the command finished (crash or kernel panic?)")  # fmt: skip
        print(f"run_in_vm: VM FAILURE: {why}", file=sys.stderr)
        if not args.verbose:
            print("run_in_vm: rerun with --verbose to see the kernel's messages", file=sys.stderr)
        return EXIT_VM_FAILURE


def default_cpus() -> int:
    # Each TCG vCPU is a host thread at 100% while the guest runs; on a 2-CPU host two of
    # them leave nothing for qemu's 9p I/O and the guest gets slower overall (measured:
    # the smoke test takes ~20 s with 1 vCPU, ~29 s with 2).
    return 2 if (os.cpu_count() or 1) >= 3 else 1


def parse_args(argv: list[str]) -> argparse.Namespace:
    doc = __doc__ or ""
    p = argparse.ArgumentParser(
        prog="run_in_vm.py",
        description="Run COMMAND inside a throw-away qemu (TCG) VM of Debian's kernel that has\n"
        "real SocketCAN (vcan0 is up): the host root is mounted read-only over virtio-9p and\n"
        "COMMAND runs in a chroot of it, in the current directory; its output streams here\n"
        "and its exit status is returned. Details: the docstring of this file.",
        epilog=doc[doc.index("Usage\n") :],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=600,
        metavar="S",
        help="kill the VM after S seconds, boot included (default: %(default)g)",
    )
    p.add_argument(
        "--memory", type=int, default=1024, metavar="MB", help="guest memory (default: %(default)s)"
    )
    p.add_argument(
        "--cpus",
        type=int,
        default=default_cpus(),
        metavar="N",
        help="virtual CPUs (default: 2, or 1 on a host with fewer than 3 CPUs, "
        "where a second TCG vCPU thread starves qemu's I/O; here: %(default)s)",
    )
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="K=V",
        help="set K=V in COMMAND's environment (K alone: copy it from here, or "
        "drop it when unset here); repeatable",
    )
    p.add_argument(
        "--vcan",
        action="append",
        metavar="NAME",
        help="vcan interface(s) to create (default: vcan0); repeatable",
    )
    p.add_argument(
        "--ip-tool",
        choices=["auto", "busybox", "iproute2"],
        default="auto",
        help="what creates the vcan interfaces: busybox ip, the host's /sbin/ip "
        "(iproute2) in the chroot, or busybox falling back to iproute2 (default)",
    )
    p.add_argument(
        "--rw",
        action="append",
        default=[],
        metavar="DIR",
        help="make host directory DIR writable in the guest, at the same path "
        "(a writable 9p share); repeatable",
    )
    p.add_argument(
        "--tmpfs",
        action="append",
        default=[],
        metavar="DIR",
        help="mount a scratch tmpfs over existing directory DIR in the guest; repeatable",
    )
    p.add_argument(
        "--results-dir",
        metavar="DIR",
        help="copy what COMMAND wrote to $RTCORE_VM_RESULTS into host DIR",
    )
    p.add_argument(
        "--kernel",
        default=os.environ.get("RTCORE_VM_KERNEL"),
        metavar="VERSION",
        help="kernel version to boot (default: newest in /boot with vcan)",
    )
    p.add_argument(
        "--no-install",
        action="store_true",
        default=os.environ.get("RTCORE_VM_NO_INSTALL") == "1",
        help="never run apt-get; fail (status 121) if packages are missing",
    )
    p.add_argument(
        "--bzimage",
        action="store_true",
        help="boot the compressed bzImage instead of the extracted vmlinux (slower)",
    )
    p.add_argument("--rebuild", action="store_true", help="rebuild the cached initramfs")
    p.add_argument(
        "--prepare",
        action="store_true",
        help="only install packages and build the initramfs; run nothing",
    )
    p.add_argument(
        "--qemu-arg",
        action="append",
        default=[],
        metavar="ARGS",
        help="extra qemu arguments (shell-split); repeatable",
    )
    p.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="show the kernel's boot messages and the qemu command line",
    )
    p.add_argument("command", nargs=argparse.REMAINDER, metavar="-- COMMAND...",
                   help="the command to run in the guest")  # fmt: skip
    args = p.parse_args(argv)
    if args.command and args.command[0] == "--":
        args.command = args.command[1:]
    if not args.command and not args.prepare:
        p.error("no COMMAND given (use: run_in_vm.py [options] -- COMMAND...)")
    args.vcan = args.vcan or ["vcan0"]
    for name in args.vcan:
        if not re.fullmatch(r"[A-Za-z0-9_.-]{1,15}", name):
            p.error(f"bad interface name: {name!r}")
    for d in args.tmpfs:
        if not os.path.isabs(d):
            p.error(f"--tmpfs needs an absolute path: {d}")
    return args


def _on_sigterm(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    # A SIGTERM (e.g. from a CI runner's timeout) should also take qemu down.
    signal.signal(signal.SIGTERM, _on_sigterm)
    return run_vm(args)


if __name__ == "__main__":
    sys.exit(main())
