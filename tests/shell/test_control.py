"""The service's bus control messages (no broker: the handler directly)."""


def test_control_messages_nested_too_deeply_are_rejected_with_a_reason() -> None:
    """A control payload nested deeper than the JSON parser's stack gets a
    ``control_rejected`` event, like any bad message; the service's state is unchanged."""
    from gcs_guidance.shell.service import GuidanceService, ServiceConfig
    from virtual_obstacles.scenario import load_scenario

    svc = GuidanceService(ServiceConfig("udpin:127.0.0.1:0", load_scenario("flight-test")))
    events: list[tuple[str, dict[str, object]]] = []
    svc.listeners.append(lambda kind, payload: events.append((kind, payload)))
    deep = b'{"avoidance": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    assert svc.apply_control_payload(deep) is False
    (rejected,) = [p for k, p in events if k == "events" and p["type"] == "control_rejected"]
    assert "nested too deeply" in str(rejected["reason"])
    assert svc.engine.config.avoidance_enabled
    assert svc.apply_control_payload(b'{"avoidance": "off"}') is True
