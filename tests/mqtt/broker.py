"""A private Mosquitto: a free 127.0.0.1 port, a generated config and password file,
no persistence. Never the system broker on 1883."""

from __future__ import annotations

import getpass
import os
import shutil
import socket
import ssl
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

USER = "gcs"
PASSWORD = "s3cret-Pa55"
INSTALL_HINT = (
    "Mosquitto is required by tests/mqtt: install it with `apt-get install mosquitto`"
    " (the README's test command does)."
)


def _find(name: str) -> str | None:
    return shutil.which(name) or next(
        (p for d in ("/usr/sbin", "/usr/local/sbin") if os.access(p := f"{d}/{name}", os.X_OK)),
        None,
    )


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout_s: float = 10.0, up: bool = True) -> None:
    """Until 127.0.0.1:``port`` accepts (``up``) or refuses connections."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                if up:
                    return
        except OSError:
            if not up:
                return
        time.sleep(0.05)
    raise TimeoutError(f"port {port} still {'closed' if up else 'open'} after {timeout_s} s")


@dataclass
class Broker:
    """One private Mosquitto; ``kill()`` and ``start()`` again reuse the same port."""

    exe: str
    workdir: Path
    port: int
    user: str = USER
    password: str = PASSWORD
    ca_file: Path | None = None  # set for a TLS broker (its self-signed certificate)
    proc: subprocess.Popen[bytes] | None = None
    starts: int = 0
    logs: list[Path] = field(default_factory=list)

    @property
    def host(self) -> str:
        return "127.0.0.1"

    def url(self, user: str | None = None, password: str | None = None, query: str = "") -> str:
        u = self.user if user is None else user
        p = self.password if password is None else password
        scheme = "mqtts" if self.ca_file is not None else "mqtt"
        return f"{scheme}://{u}:{p}@127.0.0.1:{self.port}" + (f"/?{query}" if query else "")

    def tls_context(self) -> ssl.SSLContext | None:
        return None if self.ca_file is None else ssl.create_default_context(cafile=self.ca_file)

    def start(self) -> None:
        assert self.proc is None or self.proc.poll() is not None, "already running"
        self.starts += 1
        log = self.workdir / f"mosquitto-{self.starts}.log"
        self.logs.append(log)
        with log.open("wb") as out:
            self.proc = subprocess.Popen(
                [self.exe, "-c", str(self.workdir / "mosquitto.conf")],
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        try:
            # The port may linger for a moment after a kill: retry a few times.
            wait_port(self.port, timeout_s=10.0)
        except TimeoutError:
            self.stop()
            text = log.read_text(errors="replace")
            raise RuntimeError(f"mosquitto did not start: {text}") from None
        if self.proc.poll() is not None:
            raise RuntimeError(f"mosquitto exited: {log.read_text(errors='replace')}")

    def kill(self) -> None:
        """SIGKILL, as a crashed broker (no clean disconnects)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        wait_port(self.port, up=False, timeout_s=5.0)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)

    def log_text(self) -> str:
        return "\n".join(p.read_text(errors="replace") for p in self.logs if p.exists())


def make_certificate(workdir: Path) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 (it is its own CA): (cert, key)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.fail("openssl is required for the TLS test: `apt-get install openssl`")
    cert, key = workdir / "server.crt", workdir / "server.key"
    subprocess.run(
        [openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
         "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1",
         "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    key.chmod(0o600)
    return cert, key


def make_broker(workdir: Path, tls: bool = False) -> Broker:
    exe = _find("mosquitto")
    passwd = _find("mosquitto_passwd")
    if exe is None or passwd is None:
        pytest.fail(INSTALL_HINT, pytrace=False)
    workdir.mkdir(parents=True, exist_ok=True)
    pwfile = workdir / "passwd"
    subprocess.run(
        [passwd, "-b", "-c", str(pwfile), USER, PASSWORD],
        check=True,
        capture_output=True,
        timeout=10,
    )
    pwfile.chmod(0o600)
    port = free_tcp_port()
    lines = [f"listener {port} 127.0.0.1"]
    ca_file: Path | None = None
    if tls:
        ca_file, key = make_certificate(workdir)
        lines += [f"cafile {ca_file}", f"certfile {ca_file}", f"keyfile {key}"]
    lines += [
        "allow_anonymous false",
        f"password_file {pwfile}",
        "persistence false",
        "log_dest stdout",
        "log_type error",
        "log_type warning",
        "log_type notice",
        "log_type information",
        "connection_messages true",
    ]
    if os.geteuid() == 0:
        lines.append(f"user {getpass.getuser()}")  # do not drop to 'mosquitto': keep file access
    (workdir / "mosquitto.conf").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return Broker(exe, workdir, port, ca_file=ca_file)
