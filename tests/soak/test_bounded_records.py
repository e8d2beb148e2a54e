"""The service's whole-flight records are bounded (issue 13's soak): timing series keep a
window, the track decimates and still spans the whole flight, histories keep their latest."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from gcs_guidance.shell.stats import MAX_HISTORY, Samples, ServiceStats, Track, summarize_ms


def test_samples_keep_the_latest_values_in_order() -> None:
    s = Samples(capacity=4)
    assert not s and len(s) == 0
    for v in range(1, 4):
        s.append(float(v))
    assert list(s) == [1.0, 2.0, 3.0] and s[-1] == 3.0
    for v in range(4, 11):
        s.append(float(v))
    assert len(s) == 4 and s.total == 10
    assert list(s) == [7.0, 8.0, 9.0, 10.0] == np.asarray(s).tolist()
    assert s[0] == 7.0 and s[-1] == 10.0 and s[1:3] == [8.0, 9.0]
    with pytest.raises(IndexError):
        s[4]
    summary = summarize_ms(s)
    assert summary["count"] == 10 and summary["median"] == 8.5


def test_track_decimates_and_still_spans_the_whole_flight() -> None:
    track = Track(period_s=0.1, capacity=100)
    t = 0.0
    while t < 60.0:  # 50 Hz telemetry for a minute: 600 rows at 10 Hz, 6 x the capacity
        track.offer(t, (t, 2.0 * t, -30.0))
        t = round(t + 0.02, 6)
    rows = np.asarray(track)
    assert 50 <= len(track) <= 100 and rows.shape == (len(track), 4)
    assert rows[0, 0] == 0.0 and rows[-1, 0] >= 60.0 - 2 * track.period_s
    assert np.all(np.diff(rows[:, 0]) > 0)
    assert track.period_s == pytest.approx(0.8)  # doubled three times
    assert track[-1] == tuple(rows[-1].tolist())
    for t_s, n, e, d in track:
        assert (n, e, d) == (t_s, 2.0 * t_s, -30.0)


def test_track_restarts_when_vehicle_time_goes_back() -> None:
    track = Track(period_s=0.1)
    assert track.offer(100.0, (0.0, 0.0, 0.0))
    assert not track.offer(100.05, (0.0, 0.0, 0.0))
    assert track.offer(1.0, (0.0, 0.0, 0.0))  # a reboot
    assert [r[0] for r in track] == [100.0, 1.0]


def test_histories_keep_their_latest_entries() -> None:
    stats = ServiceStats()
    for k in range(MAX_HISTORY + 5):
        stats.mode_changes.append((float(k), "AUTO"))
    assert len(stats.mode_changes) == MAX_HISTORY
    assert stats.mode_changes[0][0] == 5.0


def test_the_sims_plot_snapshots_stay_bounded_and_spread() -> None:
    """Two hours of avoidance at a snapshot every 4 s would be 1,800 map snapshots (~20 MB);
    the recorder keeps at most MAX_SNAPSHOTS, still spread over the whole flight."""
    from types import SimpleNamespace

    from gcs_guidance.shell.sim import MAX_SNAPSHOTS, _FrameRecorder

    rec = _FrameRecorder(4.0)
    rec.service = SimpleNamespace(  # type: ignore[assignment]
        engine=SimpleNamespace(state="avoiding", plan_obstacles=())
    )
    for i in range(72_000):  # 2 h at 10 Hz
        pose = SimpleNamespace(time_s=0.1 * i, north_m=0.0, east_m=0.0, yaw_rad=0.0)
        rec.on_frame(SimpleNamespace(events=(), pose=pose))  # type: ignore[arg-type]
    times = [snap[0].pose.time_s for snap in rec.snapshots]
    assert MAX_SNAPSHOTS // 2 <= len(times) < MAX_SNAPSHOTS
    assert times[0] == 0.0 and times[-1] > 0.9 * 7200.0
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert max(gaps) <= 2.0 * min(gaps) + 1e-6
