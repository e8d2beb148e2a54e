"""MQTT broker URLs as the service (``--mqtt``) and ``gcs-obstacles inject`` take them.

``mqtt://[user[:pass]@]host[:port][/?opt=value...]``; ``mqtts://`` is TLS. Options in the
query: ``ca_file``, ``insecure`` (true/false), ``keepalive`` (s), ``client_id``. From the
environment (``env``, default ``os.environ``): ``MQTT_USERNAME`` and ``MQTT_PASSWORD`` when
the URL has no user (keeps the password off command lines), ``MQTT_CA_FILE``,
``MQTT_TLS_INSECURE`` (TLS only). Keyword arguments win over the query, the query over the
environment.

Pure parsing plus the TLS context; each side turns :class:`MqttUrlError` into its own error,
with its own words before the redacted URL (``MQTT URL ...``, ``--mqtt ...``).
"""

from __future__ import annotations

import os
import ssl
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import SplitResult, parse_qsl, quote, unquote, urlsplit

DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}
QUERY_KEYS = ("ca_file", "insecure", "keepalive", "client_id")
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off", "")


class MqttUrlError(ValueError):
    """A bad broker URL. ``shown``: the URL with its password hidden; ``detail``: the field
    and the reason (``"port: must be 1..65535, got 0"``)."""

    def __init__(self, shown: str, detail: str) -> None:
        super().__init__(f"MQTT URL {shown}: {detail}")
        self.shown = shown
        self.detail = detail


def redact(url: str) -> str:
    """``url`` with any password replaced by ``***`` (for messages). Everything between the
    user's ':' and the last '@' goes, so a password with unescaped '/', '?' or '@' never
    shows (at worst a little more than the password is hidden)."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        return url
    userinfo, at, tail = rest.rpartition("@")
    if at and ":" in userinfo:
        return f"{scheme}://{userinfo.split(':', 1)[0]}:***@{tail}"
    return url


def parse_flag(value: str, where: str, shown: str) -> bool:
    """A true/false option (``1``/``0``, ``yes``/``no``, ``on``/``off``)."""
    text = value.strip().lower()
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    raise MqttUrlError(shown, f"{where}: expected true/false (1/0), got {value!r}")


@dataclass(frozen=True)
class BrokerUrl:
    """A parsed broker URL. ``password`` never appears in ``repr`` (``display`` hides it).
    ``keepalive_s`` and ``client_id`` are None when neither the URL nor the caller gave one.
    """

    host: str
    port: int
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    tls: bool = False
    ca_file: str | None = None
    tls_insecure: bool = False
    keepalive_s: int | None = None
    client_id: str | None = None

    @property
    def display(self) -> str:
        """The broker URL with the password replaced by ``***`` (safe to log)."""
        return display_url(self.host, self.port, self.username, self.password, tls=self.tls)


def display_url(
    host: str, port: int, username: str | None, password: str | None, *, tls: bool
) -> str:
    """``mqtt[s]://user:***@host:port`` (the password hidden, IPv6 hosts in brackets)."""
    scheme = "mqtts" if tls else "mqtt"
    auth = ""
    if username is not None:
        auth = quote(username, safe="") + (":***" if password else "") + "@"
    shown_host = f"[{host}]" if ":" in host else host
    return f"{scheme}://{auth}{shown_host}:{port}"


def tls_context(tls: bool, ca_file: str | None, insecure: bool) -> ssl.SSLContext | None:
    """The client's TLS context (None without TLS); ``insecure`` accepts any certificate
    and host name (test brokers only)."""
    if not tls:
        return None
    ctx = ssl.create_default_context(cafile=ca_file)
    if insecure:
        ctx.check_hostname = False
        ctx.verify_mode = ssl.CERT_NONE
    return ctx


def parse_broker_url(
    url: str,
    env: Mapping[str, str] | None = None,
    *,
    ca_file: str | None = None,
    tls_insecure: bool | None = None,
    keepalive_s: int | None = None,
    client_id: str | None = None,
) -> BrokerUrl:
    """Parse a broker URL (see the module docstring); raise :class:`MqttUrlError`."""
    env = os.environ if env is None else env
    shown = redact(url)
    parts, port = _split(url, shown)
    query = _query(parts.query, shown)
    tls = parts.scheme.lower() == "mqtts"
    username, password = _credentials(parts, env, shown)
    ca = _ca_file(ca_file if ca_file is not None else query.get("ca_file"), tls, env, shown)
    if tls_insecure is not None:
        insecure = tls_insecure
    elif "insecure" in query:
        insecure = parse_flag(query["insecure"], "insecure", shown)
    elif tls and "MQTT_TLS_INSECURE" in env:
        insecure = parse_flag(env["MQTT_TLS_INSECURE"], "MQTT_TLS_INSECURE", shown)
    else:
        insecure = False
    if insecure and not tls:
        raise MqttUrlError(shown, "insecure: needs mqtts:// (TLS)")
    keepalive = keepalive_s if keepalive_s is not None else _keepalive(query, shown)
    if keepalive is not None and not 1 <= keepalive <= 65535:
        raise MqttUrlError(shown, f"keepalive: must be 1..65535 s, got {keepalive}")
    assert parts.hostname is not None  # checked by _split
    return BrokerUrl(
        host=parts.hostname,
        port=port,
        username=username,
        password=password,
        tls=tls,
        ca_file=ca,
        tls_insecure=insecure,
        keepalive_s=keepalive,
        client_id=client_id if client_id is not None else query.get("client_id") or None,
    )


def _split(url: str, shown: str) -> tuple[SplitResult, int]:
    try:
        parts = urlsplit(url.strip())
        raw_port = parts.port
    except ValueError as err:
        raise MqttUrlError(shown, f"port: {err}") from None
    scheme = parts.scheme.lower()
    if scheme not in DEFAULT_PORTS:
        raise MqttUrlError(shown, f"scheme: must be mqtt:// or mqtts://, got {parts.scheme!r}")
    if not parts.hostname:
        raise MqttUrlError(shown, "host: missing")
    if parts.path not in ("", "/"):
        raise MqttUrlError(shown, f"path: must be empty, got {parts.path!r}")
    if parts.fragment:
        raise MqttUrlError(shown, "fragment: not allowed")
    port = raw_port if raw_port is not None else DEFAULT_PORTS[scheme]
    if not 0 < port < 65536:
        raise MqttUrlError(shown, f"port: must be 1..65535, got {port}")
    return parts, port


def _query(text: str, shown: str) -> dict[str, str]:
    query: dict[str, str] = {}
    for key, value in parse_qsl(text, keep_blank_values=True):
        if key not in QUERY_KEYS:
            raise MqttUrlError(
                shown, f"query: unknown option {key!r} (known: {', '.join(QUERY_KEYS)})"
            )
        query[key] = value
    return query


def _credentials(
    parts: SplitResult, env: Mapping[str, str], shown: str
) -> tuple[str | None, str | None]:
    if parts.username is not None:
        username: str | None = unquote(parts.username)
        password = unquote(parts.password) if parts.password is not None else None
    else:
        username = env.get("MQTT_USERNAME") or None
        password = env.get("MQTT_PASSWORD") or None
    if username == "":
        raise MqttUrlError(shown, "username: empty")
    if password is not None and username is None:
        raise MqttUrlError(shown, "password: given without a username")
    return username, password


def _ca_file(explicit: str | None, tls: bool, env: Mapping[str, str], shown: str) -> str | None:
    ca = explicit
    if ca is None and tls:
        ca = env.get("MQTT_CA_FILE") or None
    if ca is None:
        return None
    if not tls:
        raise MqttUrlError(shown, "ca_file: needs mqtts:// (TLS)")
    if not Path(ca).is_file():
        what = "ca_file" if explicit is not None else "MQTT_CA_FILE"
        raise MqttUrlError(shown, f"{what}: no such file {ca!r}")
    return ca


def _keepalive(query: Mapping[str, str], shown: str) -> int | None:
    if "keepalive" not in query:
        return None
    try:
        return int(query["keepalive"])
    except ValueError:
        raise MqttUrlError(
            shown, f"keepalive: expected whole seconds, got {query['keepalive']!r}"
        ) from None
