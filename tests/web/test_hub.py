"""The live page's server with real aiohttp client sockets: what it serves, the one schema,
controls through the MQTT path, the token and read-only rules, and bounded queues."""

from __future__ import annotations

import asyncio
import json
import re
from typing import Any

import aiohttp
import pytest

from gcs_guidance.errors import ConfigError
from gcs_guidance.shell.web import WebSettings, is_loopback
from tests.web.helpers import (
    WAIT_S,
    command,
    connected,
    event,
    make_service,
    next_message,
    serving,
    ws_url,
)

LOCAL = WebSettings(host="127.0.0.1", port=0)
BOX = {"op": "add", "id": "W1", "kind": "box", "center_ne": [300, 40], "size_m": [30, 30],
       "height_m": 100}  # fmt: skip


async def test_serves_the_page_and_its_assets_from_the_package() -> None:
    async with serving(LOCAL) as (server, _), aiohttp.ClientSession() as http:
        async with http.get(server.url) as r:
            assert r.status == 200
            assert r.content_type == "text/html"
            html = await r.text()
            # Never framed by another site; scripts and sockets only from the service itself.
            assert r.headers["X-Frame-Options"] == "DENY"
            csp = r.headers["Content-Security-Policy"]
            assert "frame-ancestors 'none'" in csp and "default-src 'self'" in csp
        scripts = re.findall(r'<script src="([^"]+)"', html)
        styles = re.findall(r'<link rel="stylesheet" href="([^"]+)"', html)
        assert scripts == ["/static/app.js"] and styles == ["/static/style.css"]
        for path in (*scripts, *styles):
            async with http.get(server.url.rstrip("/") + path) as r:
                assert r.status == 200, path
                text = await r.text()
            # Nothing from the internet: the only URL is the SVG namespace.
            urls = set(re.findall(r"https?://[^\s\"')]+", text))
            assert urls <= {"http://www.w3.org/2000/svg"}, (path, urls)
        for bad in ("/static/secret.py", "/static/..%2f__init__.py", "/nothing"):
            async with http.get(server.url.rstrip("/") + bad) as r:
                assert r.status == 404, bad


async def test_a_page_gets_what_it_draws_at_once_in_the_mqtt_payloads() -> None:
    async with connected(LOCAL) as (_, service, ws):
        got: dict[str, dict[str, Any]] = {}
        while not {"hello", "geometry", "mission", "obstacles", "track", "state"} <= set(got):
            msg = await next_message(ws)
            assert set(msg) == {"topic", "payload"}
            got[msg["topic"]] = msg["payload"]
    assert got["hello"]["controls"] == {"allowed": True, "reason": None, "token_required": False}
    assert got["hello"]["scenario"] == "single-on-path"
    # The same builders as the MQTT topics.
    assert got["obstacles"] == {"obstacles": service.obstacles_snapshot()}
    assert set(got["state"]) == set(service.state_snapshot())
    geo = got["geometry"]
    assert len(geo["cells"]) == service.engine.geometry.n_cells
    assert [lv["rings"] for lv in geo["levels"]] == [4, 4, 7]
    assert geo["radius_m"] == pytest.approx(320.0)


async def test_controls_go_through_the_service_and_answer_with_its_events() -> None:
    async with serving(LOCAL) as (server, service), aiohttp.ClientSession() as http:
        mqtt_side: list[tuple[str, dict[str, Any]]] = []
        service.listeners.append(lambda kind, p: mqtt_side.append((kind, p)))
        async with http.ws_connect(ws_url(server)) as ws:
            await command(ws, "control", {"avoidance": "off"})
            applied = await next_message(ws, event("control_applied"))
            assert applied["payload"]["avoidance"] == "off"
            assert service.engine.config.avoidance_enabled is False
            await command(ws, "control", {"avoidance": "maybe"})
            rejected = await next_message(ws, event("control_rejected"))
            assert "must be" in rejected["payload"]["reason"]

            await command(ws, "obstacles/add", {**BOX, "size_m": [-3, 30]})
            bad = await next_message(ws, event("injection_rejected"))
            assert bad["payload"]["id"] == "W1" and "size_m" in bad["payload"]["reason"]
            assert service.world.get("W1") is None

            await command(ws, "obstacles/add", BOX)
            ok = await next_message(ws, event("injection_applied"))
            assert ok["payload"]["id"] == "W1"
            obs = await next_message(ws, lambda m: m["topic"] == "obstacles")
            assert "W1" in [o["id"] for o in obs["payload"]["obstacles"]]

            move = {"op": "move", "id": "W1", "center_ne": [350, 0]}
            await command(ws, "obstacles/add", move)
            await next_message(ws, event("injection_applied"))
            moved = service.world.get("W1")
            assert moved is not None
            assert moved.center_ne == (350.0, 0.0)

            await command(ws, "obstacles/remove", {"op": "remove", "id": "W1"})
            await next_message(ws, event("injection_applied"))
            assert service.world.get("W1") is None
            await command(ws, "obstacles/remove", {"op": "add", **BOX})
            wrong = await next_message(ws, event("injection_rejected"))
            assert "topic expects op 'remove'" in wrong["payload"]["reason"]
    # The same events reached every other listener (the MQTT bridge is one).
    types = [p["type"] for kind, p in mqtt_side if kind == "events"]
    assert types.count("injection_applied") == 3 and "control_applied" in types


async def test_malformed_commands_are_refused_to_the_sender_only() -> None:
    async with connected(LOCAL) as (_, _, ws):
        await ws.send_str("{not json")
        r = await next_message(ws, event("command_rejected"))
        assert r["payload"]["reason"].startswith("invalid JSON")
        await command(ws, "obstacles/set-all", {})
        r = await next_message(ws, event("command_rejected"))
        assert "unknown topic" in r["payload"]["reason"]
        await ws.send_str(json.dumps({"topic": "control"}))
        r = await next_message(ws, event("command_rejected"))
        assert "topic" in r["payload"]["reason"]


async def test_with_a_token_the_controls_need_it() -> None:
    settings = WebSettings(host="127.0.0.1", port=0, token="s3cret")
    async with serving(settings) as (server, service), aiohttp.ClientSession() as http:
        for query in ("", "?token=wrong"):
            async with http.ws_connect(ws_url(server, query)) as ws:
                hello = await next_message(ws, lambda m: m["topic"] == "hello")
                assert hello["payload"]["controls"]["allowed"] is False
                assert hello["payload"]["controls"]["token_required"] is True
                await command(ws, "control", {"avoidance": "off"})
                r = await next_message(ws, event("command_rejected"))
                assert "token" in r["payload"]["reason"]
                # Still a live view: the state keeps coming.
                await next_message(ws, lambda m: m["topic"] == "state")
        assert service.engine.config.avoidance_enabled is True
        async with http.ws_connect(ws_url(server, "?token=s3cret")) as ws:
            hello = await next_message(ws, lambda m: m["topic"] == "hello")
            assert hello["payload"]["controls"]["allowed"] is True
            await command(ws, "control", {"avoidance": "off"})
            await next_message(ws, event("control_applied"))
        assert service.engine.config.avoidance_enabled is False


async def test_a_non_loopback_address_without_a_token_is_read_only() -> None:
    # Bound on every interface, reached (only) through loopback.
    settings = WebSettings(host="0.0.0.0", port=0)
    async with serving(settings) as (server, service), aiohttp.ClientSession() as http:
        async with http.ws_connect(ws_url(server, "?token=anything")) as ws:
            hello = await next_message(ws, lambda m: m["topic"] == "hello")
            controls = hello["payload"]["controls"]
            assert controls["allowed"] is False
            assert "read-only" in controls["reason"] and "--http-token" in controls["reason"]
            await command(ws, "obstacles/add", BOX)
            r = await next_message(ws, event("command_rejected"))
            assert r["payload"]["topic"] == "obstacles/add"
            assert "read-only" in r["payload"]["reason"]
        assert service.world.get("W1") is None
    with_token = WebSettings(host="0.0.0.0", port=0, token="t0k")
    async with serving(with_token) as (server, service), aiohttp.ClientSession() as http:
        async with http.ws_connect(ws_url(server, "?token=t0k")) as ws:
            await command(ws, "obstacles/add", BOX)
            await next_message(ws, event("injection_applied"))
        assert service.world.get("W1") is not None


async def test_a_page_of_another_site_may_not_open_the_socket() -> None:
    async with serving(LOCAL) as (server, _), aiohttp.ClientSession() as http:
        with pytest.raises(aiohttp.WSServerHandshakeError) as err:
            await http.ws_connect(ws_url(server), headers={"Origin": "http://evil.example"})
        assert err.value.status == 403
        own = f"http://127.0.0.1:{server.port}"
        async with http.ws_connect(ws_url(server), headers={"Origin": own}) as ws:
            await next_message(ws, lambda m: m["topic"] == "hello")


async def test_a_page_that_does_not_read_loses_the_oldest_and_never_blocks_guidance() -> None:
    settings = WebSettings(host="127.0.0.1", port=0, queue_size=16)
    pad = "x" * 32_000
    async with connected(settings, max_msg_size=0) as (server, service, ws):
        await next_message(ws, lambda m: m["topic"] == "hello")
        (client,) = server.clients
        # The page reads nothing now: once the socket buffers are full its queue fills
        # and the oldest go. Each publish returns at once (the service never waits).
        sent = 0
        while client.dropped == 0:
            assert sent < 20_000, "nothing was ever dropped"
            service.bus_event("flood", seq=sent, pad=pad)
            sent += 1
            await asyncio.sleep(0)
        for _ in range(40):
            service.bus_event("flood", seq=sent, pad=pad)
            sent += 1
        assert len(client.queue) == client.queue_size
        # The queue may also hold a kept-newest message (obstacles, say): count the floods.
        kept = sum(1 for _, text in client.queue if '"flood"' in text)
        assert kept >= client.queue_size - 4
        dropped_then = client.dropped
        seqs: list[int] = []
        while not seqs or seqs[-1] != sent - 1:
            msg = await next_message(ws, event("flood"), timeout_s=WAIT_S)
            seqs.append(msg["payload"]["seq"])
    assert seqs == sorted(set(seqs)), "out of order or repeated"
    assert len(seqs) < sent, "some were dropped"
    # The newest survive: the last queue_size ones arrive, the dropped ones are older.
    # Messages the service publishes meanwhile (state, at its own rate) may push out a few
    # more of the oldest floods: the newest ``kept`` less those arrive, in order.
    newest = kept - (client.dropped - dropped_then)
    assert newest >= kept - 4
    assert seqs[-newest:] == list(range(sent - newest, sent))
    assert client.dropped >= 40


def test_settings_from_the_command_line() -> None:
    s = WebSettings.parse("127.0.0.1:8080", env={})
    assert (s.host, s.port, s.token, s.loopback) == ("127.0.0.1", 8080, None, True)
    assert WebSettings.parse("[::1]:0", env={}).host == "::1"
    for bare in ("8080", ":8080"):  # loopback by default
        assert WebSettings.parse(bare, env={}) == WebSettings(host="127.0.0.1", port=8080)
    env_token = WebSettings.parse("0.0.0.0:80", env={"GCS_HTTP_TOKEN": "abc"})
    assert env_token.token == "abc" and "abc" not in repr(env_token)
    assert WebSettings.parse("0.0.0.0:80", token="x", env={"GCS_HTTP_TOKEN": "y"}).token == "x"
    assert WebSettings.parse("0.0.0.0:80", env={}).read_only_reason is not None
    assert WebSettings.parse("0.0.0.0:80", token="x", env={}).read_only_reason is None
    for bad, part in (
        ("http://127.0.0.1:80", "not a URL"),
        ("localhost", "HOST:PORT"),
        ("127.0.0.1:http", "port"),
        ("127.0.0.1:70000", "port"),
        ("::1:80", "brackets"),
    ):
        with pytest.raises(ConfigError, match=part):
            WebSettings.parse(bad, env={})
    assert is_loopback("localhost") and is_loopback("127.8.0.1") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("::") and not is_loopback("gcs.local")


def test_service_builds_without_a_page() -> None:
    assert make_service().web is None


async def test_stopping_does_not_wait_for_a_page_that_reads_nothing() -> None:
    settings = WebSettings(host="127.0.0.1", port=0, queue_size=16)
    async with connected(settings, max_msg_size=0) as (server, service, ws):
        await next_message(ws, lambda m: m["topic"] == "hello")
        (client,) = server.clients
        sent = 0
        while client.dropped == 0:  # the page's socket is full and it reads nothing
            assert sent < 20_000
            service.bus_event("flood", seq=sent, pad="x" * 32_000)
            sent += 1
            await asyncio.sleep(0)
        # Bounded by the server's own limits (1 s to drain, 2.5 s per close, 1 s shutdown),
        # far inside this one, which only keeps a broken stop from hanging the suite.
        await asyncio.wait_for(server.stop(), WAIT_S)
        assert server.clients == set() or all(c.closed for c in server.clients)
