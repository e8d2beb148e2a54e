"""Injection messages: parsing, validation naming id and reason, and pure application."""

from __future__ import annotations

import json
import math

import pytest

from virtual_obstacles.errors import InjectionError, ObstaclesError
from virtual_obstacles.injection import (
    MAX_PAYLOAD_BYTES,
    AddObstacle,
    MoveObstacle,
    RemoveObstacle,
    SetObstacles,
    apply_injection,
    injection_to_json,
    parse_injection,
)
from virtual_obstacles.solids import Box, Cylinder

A = Box("A", (100.0, 0.0), (20.0, 20.0), 0.0, 100.0)
T = Cylinder("T", (0.0, 200.0), 5.0, 60.0)
ADD_BOX = {"op": "add", "id": "X", "kind": "box", "center_ne": [50, 20], "size_m": [10, 4],
           "yaw_deg": 90, "height_m": 80}  # fmt: skip


def msg(**fields: object) -> str:
    return json.dumps(fields)


class TestParse:
    def test_add_box(self) -> None:
        inj = parse_injection(json.dumps(ADD_BOX).encode())
        assert isinstance(inj, AddObstacle)
        assert inj.obstacle == Box("X", (50.0, 20.0), (10.0, 4.0), math.pi / 2, 80.0)
        assert inj.op == "add" and inj.obstacle_id == "X"

    def test_add_cylinder(self) -> None:
        inj = parse_injection(msg(op="add", id="C", kind="cylinder", center_ne=[1, 2],
                                  radius_m=3, height_m=40))  # fmt: skip
        assert isinstance(inj, AddObstacle)
        assert inj.obstacle == Cylinder("C", (1.0, 2.0), 3.0, 40.0)

    def test_move_remove_set(self) -> None:
        move = parse_injection(msg(op="move", id="A", center_ne=[5, 6], yaw_deg=180))
        assert move == MoveObstacle("A", (5.0, 6.0), math.pi)
        assert parse_injection(msg(op="move", id="A", center_ne=[5, 6])).yaw_rad is None  # type: ignore[union-attr]
        assert parse_injection(msg(op="remove", id="A")) == RemoveObstacle("A")
        assert parse_injection(msg(op="set", obstacles=[])) == SetObstacles(())
        box = {k: v for k, v in ADD_BOX.items() if k != "op"}
        inj = parse_injection(json.dumps({"op": "set", "obstacles": [box, {**box, "id": "Y"}]}))
        assert isinstance(inj, SetObstacles) and [o.id for o in inj.obstacles] == ["X", "Y"]

    @pytest.mark.parametrize(
        "injection",
        [
            AddObstacle(A),
            AddObstacle(T),
            MoveObstacle("A", (1.0, 2.0), 0.5),
            MoveObstacle("T", (1.0, 2.0)),
            RemoveObstacle("A"),
            SetObstacles((A, T)),
        ],
    )
    def test_json_round_trip(self, injection: object) -> None:
        again = parse_injection(injection_to_json(injection))  # type: ignore[arg-type]
        assert again == injection

    @pytest.mark.parametrize(
        ("payload", "obstacle_id", "reason"),
        [
            (b"{not json", None, "invalid JSON"),
            (b"\xff\xfe", None, "invalid JSON"),
            ("[1, 2]", None, "must be a JSON object"),
            (msg(id="X"), "X", "op: required"),
            (msg(op="explode", id="X"), "X", "op: must be one of"),
            (msg(op=3, id="X"), "X", "op: must be a string"),
            (msg(op="remove"), None, "id: required"),
            (msg(op="remove", id=7), None, "id: must be a string"),
            (msg(op="remove", id="X", colour="red"), "X", "colour: unknown key"),
            (json.dumps({**ADD_BOX, "mass_kg": 2}), "X", "mass_kg: unknown key"),
            (json.dumps({**ADD_BOX, "radius_m": 2}), "X", "radius_m: unknown key"),
            (json.dumps({**ADD_BOX, "size_m": [10, -2]}), "X", "size_m: must be positive"),
            (json.dumps({**ADD_BOX, "size_m": [10]}), "X", "size_m: must have 2 elements"),
            (json.dumps({**ADD_BOX, "height_m": "tall"}), "X", "height_m: must be a number"),
            (json.dumps({**ADD_BOX, "height_m": True}), "X", "height_m: must be a number"),
            (json.dumps({**ADD_BOX, "kind": "sphere"}), "X", "kind: must be 'box' or"),
            ('{"op": "add", "id": "X", "kind": "cylinder", "center_ne": [0, NaN],'
             ' "radius_m": 1, "height_m": 1}', None, "non-finite"),
            (msg(op="move", id="A"), "A", "center_ne: required"),
            (msg(op="move", id="A", center_ne=[1, 2], size_m=[1, 1]), "A", "size_m: unknown"),
            (msg(op="set"), None, "obstacles: required"),
            (msg(op="set", obstacles={}), None, "obstacles: must be an array"),
            (msg(op="set", obstacles=[{**ADD_BOX, "op": "add"}]), "X", "obstacles[0].op: unknown"),
            (json.dumps({"op": "set", "obstacles": [
                {k: v for k, v in ADD_BOX.items() if k != "op"},
                {k: v for k, v in ADD_BOX.items() if k != "op"}]}), "X", "duplicate id"),
            (json.dumps({"op": "set", "obstacles": [
                {"id": "Q", "kind": "box", "center_ne": [0, 0], "size_m": [0, 1],
                 "height_m": 1}]}), "Q", "obstacles[0].size_m: must be positive"),
        ],
    )  # fmt: skip
    def test_invalid_messages_name_id_and_reason(
        self, payload: str | bytes, obstacle_id: str | None, reason: str
    ) -> None:
        with pytest.raises(InjectionError) as info:
            parse_injection(payload)
        err = info.value
        assert err.obstacle_id == obstacle_id
        assert reason in err.reason
        assert reason in str(err) and "\n" not in str(err)
        assert isinstance(err, ObstaclesError) and isinstance(err, ValueError)

    def test_oversized_payload(self) -> None:
        with pytest.raises(InjectionError, match="exceeds"):
            parse_injection(b" " * (MAX_PAYLOAD_BYTES + 1))


class TestApply:
    def test_add_appends_without_touching_the_input(self) -> None:
        before = (A,)
        after = apply_injection(before, AddObstacle(T))
        assert after == (A, T) and before == (A,)

    def test_move_keeps_order_size_and_id(self) -> None:
        after = apply_injection((A, T), MoveObstacle("A", (10.0, 10.0), 0.3))
        assert after[0] == Box("A", (10.0, 10.0), (20.0, 20.0), 0.3, 100.0)
        assert after[1] is T
        moved = apply_injection((A, T), MoveObstacle("T", (1.0, 1.0)))[1]
        assert moved == Cylinder("T", (1.0, 1.0), 5.0, 60.0)

    def test_remove_and_set(self) -> None:
        assert apply_injection((A, T), RemoveObstacle("A")) == (T,)
        assert apply_injection((A,), SetObstacles((T,))) == (T,)
        assert apply_injection((A,), SetObstacles(())) == ()

    def test_rejections(self) -> None:
        with pytest.raises(InjectionError, match="already exists") as info:
            apply_injection((A,), AddObstacle(A))
        assert info.value.obstacle_id == "A"
        with pytest.raises(InjectionError, match="no such obstacle") as info:
            apply_injection((A,), RemoveObstacle("Z"))
        assert info.value.obstacle_id == "Z"
        with pytest.raises(InjectionError, match="no such obstacle"):
            apply_injection((), MoveObstacle("Z", (0.0, 0.0)))
        with pytest.raises(InjectionError, match="boxes only"):
            apply_injection((T,), MoveObstacle("T", (0.0, 0.0), 1.0))

    def test_obstacle_on_top_of_the_vehicle_is_rejected(self) -> None:
        vehicle = (100.0, 5.0, -40.0)
        with pytest.raises(InjectionError, match="encloses the vehicle") as info:
            apply_injection((), AddObstacle(A), vehicle_pos_ned=vehicle)
        assert info.value.obstacle_id == "A"
        with pytest.raises(InjectionError, match="encloses"):
            apply_injection((T,), MoveObstacle("T", (100.0, 0.0)), vehicle_pos_ned=vehicle)
        with pytest.raises(InjectionError, match="encloses"):
            apply_injection((), SetObstacles((T, A)), vehicle_pos_ned=vehicle)
        # Above a short obstacle is fine; so is beside it unless a clearance is asked for.
        low = Cylinder("L", (100.0, 5.0), 5.0, 20.0)
        assert apply_injection((), AddObstacle(low), vehicle_pos_ned=vehicle) == (low,)
        beside = (100.0, 15.0, -40.0)
        assert apply_injection((), AddObstacle(A), vehicle_pos_ned=beside) == (A,)
        with pytest.raises(InjectionError, match=r"5\.0 m from the vehicle"):
            apply_injection((), AddObstacle(A), vehicle_pos_ned=beside, min_clearance_m=10.0)


def test_deeply_nested_json_is_rejected_not_raised() -> None:
    """Nesting deeper than the JSON parser's stack (a fuzzer's favourite) is an invalid
    message with a reason, like any other, not a RecursionError that ends the session."""
    deep = b'{"op": "add", "id": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    with pytest.raises(InjectionError, match="nested too deeply"):
        parse_injection(deep)


class TestPhysicalBounds:
    """Issue 13: centres at 1e308 or sizes of 5e-324 were accepted (and overflowed in the
    world's distance); a set of 2,500 obstacles was accepted."""

    @pytest.mark.parametrize(
        ("field", "value", "reason"),
        [
            ("center_ne", [1e308, 0], "center_ne[0]: must be within [-100000, 100000] m"),
            ("center_ne", [0, -100_001], "center_ne[1]: must be within [-100000, 100000] m"),
            ("size_m", [5e-324, 4], "size_m[0]: must be within [0.1, 10000] m, got 4.94066e-324"),
            ("size_m", [10, 1e6], "size_m[1]: must be within [0.1, 10000] m"),
            ("height_m", 20_000, "height_m: must be within [0.1, 10000] m"),
            ("yaw_deg", 1e300, "yaw_deg: must be within [-360, 360] deg"),
        ],
    )
    def test_absurd_values_rejected_with_the_bound(
        self, field: str, value: object, reason: str
    ) -> None:
        with pytest.raises(InjectionError) as exc:
            parse_injection(json.dumps({**ADD_BOX, field: value}))
        assert exc.value.obstacle_id == "X" and reason in exc.value.reason

    def test_bounds_are_inclusive(self) -> None:
        edge = {**ADD_BOX, "center_ne": [100_000, -100_000], "size_m": [0.1, 10_000]}
        inj = parse_injection(json.dumps({**edge, "height_m": 10_000, "yaw_deg": -360}))
        assert isinstance(inj, AddObstacle)
        cyl = {"op": "add", "id": "C", "kind": "cylinder", "center_ne": [0, 0], "height_m": 1}
        with pytest.raises(InjectionError, match=r"radius_m: must be within \[0.1, 10000\] m"):
            parse_injection(json.dumps({**cyl, "radius_m": 0.01}))

    def test_more_than_max_obstacles_rejected(self) -> None:
        from virtual_obstacles.solids import MAX_OBSTACLES

        def box(i: int) -> dict[str, object]:
            return {"id": f"b{i}", "kind": "box", "center_ne": [i, 0], "size_m": [1, 1],
                    "height_m": 10}  # fmt: skip

        ok = parse_injection(msg(op="set", obstacles=[box(i) for i in range(MAX_OBSTACLES)]))
        assert isinstance(ok, SetObstacles) and len(ok.obstacles) == MAX_OBSTACLES
        with pytest.raises(InjectionError, match="201 obstacles, at most 200 allowed"):
            parse_injection(msg(op="set", obstacles=[box(i) for i in range(MAX_OBSTACLES + 1)]))
        # adding one more to a full world is rejected too, and changes nothing
        full = ok.obstacles
        add = parse_injection(msg(op="add", **box(MAX_OBSTACLES)))
        with pytest.raises(InjectionError, match="already has 200 obstacles"):
            apply_injection(full, add)
