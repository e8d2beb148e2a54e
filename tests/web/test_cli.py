"""``--http`` on the command line: ``run`` serves the page as a real process, and a bad
address is refused before anything starts."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from gcs_guidance.shell.cli import main
from tests.web.helpers import WAIT_S, event, next_message
from tests.web.helpers import command as send_command

BIN = Path(sys.executable).parent


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _hello(url: str, proc: subprocess.Popen[bytes]) -> dict[str, Any]:
    """The page's first message, once the process serves it (waits for it to listen)."""
    deadline = time.monotonic() + WAIT_S
    async with aiohttp.ClientSession() as http:
        while True:
            assert proc.poll() is None, proc.communicate()[1].decode()
            try:
                async with http.ws_connect(url) as ws:
                    msg = await next_message(ws, lambda m: m["topic"] == "hello")
                    await next_message(ws, lambda m: m["topic"] == "state")
                    hello: dict[str, Any] = msg["payload"]
                    return hello
            except aiohttp.ClientConnectionError:
                assert time.monotonic() < deadline, "the page never came up"
                await asyncio.sleep(0.2)


@pytest.mark.parametrize("token", [None, "from-env"])
async def test_run_serves_the_page_until_stopped(token: str | None) -> None:
    http_port = free_port(socket.SOCK_STREAM)
    env = {k: v for k, v in os.environ.items() if k != "GCS_HTTP_TOKEN"}
    if token is not None:
        env["GCS_HTTP_TOKEN"] = token
    proc = subprocess.Popen(
        [str(BIN / "gcs-guidance"), "run", "--scenario", "empty",
         "--connect", f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
         "--http", f"127.0.0.1:{http_port}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip
    try:
        hello = await _hello(f"ws://127.0.0.1:{http_port}/ws", proc)
        assert hello["scenario"] == "empty"
        assert hello["controls"]["token_required"] is (token is not None)
        assert hello["controls"]["allowed"] is (token is None)
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 0, err.decode()
    assert f"live page on http://127.0.0.1:{http_port}/" in err.decode()


async def test_run_with_http_token_gives_the_controls_to_that_token_only() -> None:
    """``--http-token`` on the command line: a page without it, or with another (even the
    one in $GCS_HTTP_TOKEN, which the option overrides), may watch but not control; the
    page opened with it controls the service."""
    http_port = free_port(socket.SOCK_STREAM)
    env = {**os.environ, "GCS_HTTP_TOKEN": "env-token"}
    proc = subprocess.Popen(
        [str(BIN / "gcs-guidance"), "run", "--scenario", "empty",
         "--connect", f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
         "--http", f"127.0.0.1:{http_port}", "--http-token", "cli-token"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip
    url = f"ws://127.0.0.1:{http_port}/ws"
    try:
        hello = await _hello(url, proc)  # waits for the process to serve
        assert hello["controls"]["token_required"] is True
        async with aiohttp.ClientSession() as http:
            for query in ("", "?token=wrong", "?token=env-token"):
                async with http.ws_connect(url + query) as ws:
                    hello_msg = await next_message(ws, lambda m: m["topic"] == "hello")
                    assert hello_msg["payload"]["controls"]["allowed"] is False, query
                    await send_command(ws, "control", {"avoidance": "off"})
                    refused = await next_message(ws, event("command_rejected"))
                    assert "token" in refused["payload"]["reason"], query
            async with http.ws_connect(url + "?token=cli-token") as ws:
                hello_msg = await next_message(ws, lambda m: m["topic"] == "hello")
                assert hello_msg["payload"]["controls"]["allowed"] is True
                # Nothing refused has changed anything: avoidance is still on.
                assert hello_msg["payload"]["avoidance_enabled"] is True
                await send_command(ws, "control", {"avoidance": "off"})
                applied = await next_message(ws, event("control_applied"))
                assert applied["payload"]["avoidance"] == "off"
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 0, err.decode()
    assert "cli-token" not in err.decode()  # a secret is never logged


@pytest.mark.parametrize("command", [["sim"], ["run", "--connect", "udpin:0.0.0.0:14550",
                                               "--scenario", "empty"]])  # fmt: skip
def test_a_bad_address_is_refused_at_once(
    command: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        main([*command, "--http", "http://localhost:8080"])
    assert exit_.value.code == 2
    assert "HOST:PORT" in capsys.readouterr().err


def test_a_port_in_use_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        code = main(
            ["run", "--scenario", "empty", "--http", f"127.0.0.1:{port}",
             "--connect", f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"]
        )  # fmt: skip
    assert code == 2
    assert f"--http 127.0.0.1:{port}: cannot listen" in capsys.readouterr().err
