"""Fault injection (``vio_backend.sim.faults``): each fault on a small synthetic stream
(what changed, how many, the same with the same seed), its parsing, and the simulate
command's ``--fault`` and ``--from-bag`` options end to end."""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from vio_backend.core.camera import CameraModel
from vio_backend.core.config import Config
from vio_backend.io import messages as m
from vio_backend.io.bag import bag_summary, read_logged, read_messages
from vio_backend.sim import command
from vio_backend.sim.bag_maker import (TOPICS, StreamMessage, recording_messages,
                                       synthetic_recording)
from vio_backend.sim.faults import (FaultContext, apply_stream_faults, channel_names,
                                    parse_fault, read_fault_record, stamp_of)
from vio_backend.sim.features import TrackParams

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"
NS = 10**9
CFG = Config()
TYPES = m.RosbagsTypes()
Stream = list[StreamMessage]


@pytest.fixture(scope="module")
def stream() -> Stream:
    """4 s of a synthetic recording: 801 IMU samples, 81 images of 30 tracks."""
    recording = synthetic_recording(CFG, TrackParams(target_per_frame=30), seed=1,
                                    duration_s=4.0)
    return recording_messages(recording, CFG, TYPES)


def context(stream: Stream) -> FaultContext:
    return FaultContext(TYPES, CameraModel.from_config(CFG), stream[0].log_ns)


def inject(stream: Stream, *faults: str, seed: int = 0) -> tuple[Stream, list[dict[str, Any]]]:
    return apply_stream_faults(stream, [parse_fault(f) for f in faults], context(stream), seed)


def of_topic(stream: Stream, topic: str) -> Stream:
    return [item for item in stream if item.topic == topic]


def imu_values(item: StreamMessage) -> np.ndarray:
    sample = m.imu_from_msg(item.msg)
    return np.r_[sample.gyro, sample.acc]


def seconds(item: StreamMessage, stream: Stream) -> float:
    return (stamp_of(item) - stream[0].log_ns) / NS


def simulate(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return command.run(parser.parse_args(argv))


# --------------------------------------------------------------------------- parsing


def test_parse_fills_defaults_and_reads_values():
    spec = parse_fault("imu-gap:start=20,duration=0.5")
    assert (spec.name, spec.params) == ("imu-gap", {"start": 20.0, "duration": 0.5})
    assert parse_fault("imu-reorder").params == {"max_ms": 50.0, "fraction": 0.1,
                                                 "start": 0.0, "duration": None}
    assert parse_fault("time-jump").params == {"at": None, "back": None}
    assert parse_fault("imu-spike:at=3").params == {"at": 3.0, "duration": 0.3, "acc": 60.0}


@pytest.mark.parametrize("text, reason", [
    ("imu-fire", "unknown fault 'imu-fire'; known: imu-nan"),
    ("imu-nan:ratio=0.1", "expected k=v with k one of fraction, start, duration"),
    ("imu-nan:fraction", "expected k=v"),
    ("imu-nan:fraction=lots", "fraction='lots' is not a number"),
    ("imu-nan:fraction=1.5", "fraction=1.5 must be in [0, 1]"),
    ("imu-gap:start=3", "needs duration"),
    ("imu-spike", "needs at"),
    ("camera-blackout:start=1,duration=0", "duration=0 must be > 0"),
    ("truncate:keep=1", "keep=1 must be in (0, 1)"),
    ("imu-nan:fraction=nan", "is not finite"),
])
def test_parse_refuses_with_the_reason(text: str, reason: str):
    with pytest.raises(ValueError) as error:
        parse_fault(text)
    assert reason in str(error.value)


# --------------------------------------------------------------------------- stream faults


def test_imu_nan_hits_one_component_of_that_fraction(stream):
    faulty, (record,) = inject(stream, "imu-nan:fraction=0.05")
    before, after = of_topic(stream, "/imu0"), of_topic(faulty, "/imu0")
    assert len(after) == len(before) == 801
    bad = [i for i, item in enumerate(after) if not np.all(np.isfinite(imu_values(item)))]
    assert len(bad) == record["messages"] == round(0.05 * 801)
    for i in bad:
        values, original = imu_values(after[i]), imu_values(before[i])
        assert np.sum(~np.isfinite(values)) == 1
        np.testing.assert_array_equal(values[np.isfinite(values)],
                                      original[np.isfinite(values)])
    kinds = {str(v) for i in bad for v in imu_values(after[i]) if not np.isfinite(v)}
    assert kinds == {"nan", "inf", "-inf"}
    assert [stamp_of(x) for x in after] == [stamp_of(x) for x in before]


def test_same_seed_same_faults_other_seed_other_samples(stream):
    def hit(seed: int) -> list[int]:
        faulty, _ = inject(stream, "imu-nan:fraction=0.05", seed=seed)
        return [stamp_of(x) for x in of_topic(faulty, "/imu0")
                if not np.all(np.isfinite(imu_values(x)))]

    assert hit(3) == hit(3)
    assert hit(3) != hit(4)


def test_window_confines_a_fraction_fault(stream):
    faulty, (record,) = inject(stream, "imu-nan:fraction=0.5,start=2,duration=1")
    bad = [seconds(x, stream) for x in of_topic(faulty, "/imu0")
           if not np.all(np.isfinite(imu_values(x)))]
    assert record["of"] == 200 and len(bad) == 100
    assert min(bad) >= 2.0 and max(bad) < 3.0


def test_feature_nan_hits_that_fraction_of_points(stream):
    faulty, (record,) = inject(stream, "feature-nan:fraction=0.02")
    clouds = of_topic(faulty, "/cam0/features")
    total = sum(len(x.msg.points) for x in clouds)
    bad = sum(not (math.isfinite(p.x) and math.isfinite(p.y))
              for x in clouds for p in x.msg.points)
    assert bad == record["features"] == round(0.02 * total) and record["of"] == total
    assert sum(m.features_from_msg(x.msg).dropped for x in clouds) == bad


def test_imu_duplicates_repeat_the_stamp_half_identical(stream):
    faulty, (record,) = inject(stream, "imu-duplicates:fraction=0.1")
    imu = of_topic(faulty, "/imu0")
    assert len(imu) == 801 + round(0.1 * 801)
    repeats = [(a, b) for a, b in zip(imu, imu[1:]) if stamp_of(a) == stamp_of(b)]
    assert len(repeats) == record["identical"] + record["different"] == 80
    differences = [np.abs(imu_values(a) - imu_values(b)).max() for a, b in repeats]
    assert sum(d == 0.0 for d in differences) == record["identical"] == 40
    assert all(0.0 < d < 0.1 for d in differences if d != 0.0)
    assert all(a.log_ns == b.log_ns for a, b in repeats)


def test_imu_reorder_delays_log_time_only(stream):
    faulty, (record,) = inject(stream, "imu-reorder:max_ms=50,fraction=0.1")
    assert len(faulty) == len(stream)
    assert [x.log_ns for x in faulty] == sorted(x.log_ns for x in faulty)
    original = {stamp_of(x): x.log_ns for x in of_topic(stream, "/imu0")}
    delays = [x.log_ns - original[stamp_of(x)] for x in of_topic(faulty, "/imu0")]
    assert sum(d > 0 for d in delays) == record["delayed"] == 80
    assert min(delays) >= 0 and max(delays) <= 50_000_000
    stamps = [stamp_of(x) for x in of_topic(faulty, "/imu0")]
    assert sorted(stamps) == sorted(original) and stamps != sorted(stamps)
    late = sum(t < max(stamps[:i]) for i, t in enumerate(stamps) if i)
    assert late == record["arrive_out_of_order"] > 0


def test_imu_gap_removes_the_interval(stream):
    faulty, (record,) = inject(stream, "imu-gap:start=1.5,duration=0.5")
    gone = [seconds(x, stream) for x in of_topic(stream, "/imu0")
            if 1.5 <= seconds(x, stream) < 2.0]
    assert record["removed"] == len(gone) == 100
    assert record["interval_s"] == [1.5, 2.0]
    assert not [x for x in of_topic(faulty, "/imu0") if 1.5 <= seconds(x, stream) < 2.0]
    assert len(faulty) == len(stream) - 100
    assert len(of_topic(faulty, "/cam0/features")) == len(of_topic(stream, "/cam0/features"))


def test_camera_blackout_removes_feature_messages_only(stream):
    faulty, (record,) = inject(stream, "camera-blackout:start=1,duration=1")
    assert record["removed"] == 20
    clouds = [seconds(x, stream) for x in of_topic(faulty, "/cam0/features")]
    assert len(clouds) == 61 and not [t for t in clouds if 1.0 <= t < 2.0]
    assert len(of_topic(faulty, "/imu0")) == 801
    assert len(of_topic(faulty, "/cam0/camera_info")) == 81


def test_camera_time_shift_moves_the_camera_stamps_only(stream):
    faulty, (record,) = inject(stream, "camera-time-shift:ms=12.5")
    assert record["messages"] == 81 and record["shift_ns"] == 12_500_000
    for topic in ("/cam0/features", "/cam0/camera_info"):
        before, after = of_topic(stream, topic), of_topic(faulty, topic)
        assert [stamp_of(a) for a in after] == [stamp_of(b) - 12_500_000 for b in before]
        assert [a.log_ns for a in after] == [b.log_ns for b in before]
        assert all(m.features_from_msg(a.msg).frame.ids.tolist()
                   == m.features_from_msg(b.msg).frame.ids.tolist()
                   for a, b in zip(before, after) if topic == "/cam0/features")
    assert of_topic(faulty, "/imu0") == of_topic(stream, "/imu0")


def test_outliers_move_features_to_random_pixels_consistently(stream):
    faulty, (record,) = inject(stream, "outliers:fraction=0.1")
    camera = CameraModel.from_config(CFG)
    moved = 0
    for before, after in zip(of_topic(stream, "/cam0/features"),
                             of_topic(faulty, "/cam0/features")):
        a, b = m.features_from_msg(before.msg), m.features_from_msg(after.msg)
        np.testing.assert_array_equal(a.frame.ids, b.frame.ids)
        changed = np.any(a.frame.xy != b.frame.xy, axis=1)
        np.testing.assert_array_equal(changed, np.any(a.uv != b.uv, axis=1))
        moved += int(changed.sum())
        if changed.any():
            assert np.all(camera.in_image(b.uv[changed]))
            np.testing.assert_allclose(camera.undistort(b.uv[changed]), b.frame.xy[changed],
                                       atol=1e-5)
    total = sum(len(x.msg.points) for x in of_topic(stream, "/cam0/features"))
    assert moved == record["features"] == round(0.1 * total)


def test_frame_drop_removes_a_fraction_of_the_images_only(stream):
    faulty, (record,) = inject(stream, "frame-drop:fraction=0.1,start=1")
    images, kept = of_topic(stream, "/cam0/features"), of_topic(faulty, "/cam0/features")
    late = [item for item in images if seconds(item, stream) >= 1.0]
    assert record["of"] == len(late) and record["messages"] == round(0.1 * len(late)) > 0
    assert len(kept) == len(images) - record["messages"]
    assert {id(i.msg) for i in images} >= {id(i.msg) for i in kept}
    assert all(seconds(i, stream) >= 1.0 for i in images if i not in kept)
    assert of_topic(faulty, "/imu0") == of_topic(stream, "/imu0")


def test_wrong_associations_swap_ids_in_pairs(stream):
    faulty, (record,) = inject(stream, "wrong-associations:fraction=0.2")
    swapped = 0
    for before, after in zip(of_topic(stream, "/cam0/features"),
                             of_topic(faulty, "/cam0/features")):
        a, b = m.features_from_msg(before.msg).frame, m.features_from_msg(after.msg).frame
        np.testing.assert_array_equal(a.xy, b.xy)            # the same physical points
        assert sorted(a.ids) == sorted(b.ids)                # the same tracks
        changed = a.ids != b.ids
        assert changed.sum() == 2 * round(0.2 * len(a) / 2)  # 30 tracks: 3 pairs
        mapping = dict(zip(a.ids[changed], b.ids[changed]))
        assert all(mapping[mapping[i]] == i for i in mapping)  # pairwise swaps
        swapped += int(changed.sum())
    assert swapped == record["features"] == 81 * 6


def test_track_switches_follow_the_nearest_feature_until_it_leaves(stream):
    faulty, (record,) = inject(stream, "track-switches:fraction=0.1,noise_px=0")
    follows: dict[int, int] = {}
    ended: set[int] = set()
    switches = 0
    for before, after in zip(of_topic(stream, "/cam0/features"),
                             of_topic(faulty, "/cam0/features")):
        a, b = m.features_from_msg(before.msg).frame, m.features_from_msg(after.msg).frame
        true = {int(t): xy for t, xy in zip(a.ids, a.xy)}
        reported = {int(t): xy for t, xy in zip(b.ids, b.xy)}
        assert len(reported) == len(b)                       # one row per track
        assert not ended & set(reported)                     # an ended track stays ended
        for track, target in list(follows.items()):          # switched: the point it took
            if target in true:
                np.testing.assert_array_equal(reported[track], true[target])
            else:
                assert track not in reported
                ended.add(track)
                del follows[track]
        new, free = 0, len(b) - len(follows)
        for track, xy in reported.items():
            if track in follows:
                continue
            if track in true and np.array_equal(xy, true[track]):
                continue                                     # its own point
            others = [t for t in true if t != track]
            nearest = min(others, key=lambda t: float(np.sum((true[t] - true[track]) ** 2)))
            np.testing.assert_array_equal(xy, true[nearest])
            follows[track] = nearest
            new += 1
        assert new == min(math.floor(0.1 * len(b) + 0.5), free)  # of those still free
        switches += new
    assert switches == record["switches"] > 50 and len(ended) == record["ended"] > 0
    noisy, _ = inject(stream, "track-switches:fraction=0.1,noise_px=0.3")
    focal = CFG.K[0, 0]
    offsets = []
    for x, y in zip(of_topic(faulty, "/cam0/features"), of_topic(noisy, "/cam0/features")):
        fx, fy = m.features_from_msg(x.msg).frame, m.features_from_msg(y.msg).frame
        np.testing.assert_array_equal(fx.ids, fy.ids)             # the same switches
        offsets.append(np.linalg.norm(fx.xy - fy.xy, axis=1) * focal)
    moved = np.concatenate(offsets)
    moved = moved[moved > 0]                                       # the followers
    assert len(moved) > 100 and 0.27 < np.sqrt(np.mean(moved ** 2) / 2) < 0.33


def test_track_switches_without_follow_end_the_tracks(stream):
    faulty, (record,) = inject(stream, "track-switches:fraction=0.1,follow=0")
    ended: set[int] = set()
    for before, after in zip(of_topic(stream, "/cam0/features"),
                             of_topic(faulty, "/cam0/features")):
        a, b = m.features_from_msg(before.msg).frame, m.features_from_msg(after.msg).frame
        true = {int(t): xy for t, xy in zip(a.ids, a.xy)}
        assert not ended & set(int(t) for t in b.ids)
        for track, xy in zip(b.ids, b.xy):
            np.testing.assert_array_equal(xy, true[int(track)])  # the others untouched
        lost = set(true) - set(int(t) for t in b.ids) - ended
        assert len(lost) == math.floor(0.1 * len(set(true) - ended) + 0.5)  # halves up
        ended |= lost
    assert len(ended) == record["switches"] == record["ended"] > 50


def test_malformed_cycles_through_the_kinds(stream):
    faulty, (record,) = inject(stream, "malformed:fraction=0.1")
    assert record["messages"] == 8 and record["kinds"] == {
        "empty": 2, "unnamed": 2, "extra-channel": 2, "mismatched-lengths": 2}
    pairs = [(a, b) for a, b in zip(of_topic(stream, "/cam0/features"),
                                    of_topic(faulty, "/cam0/features")) if a.msg is not b.msg]
    kinds = []
    for before, after in pairs:
        original = m.features_from_msg(before.msg).frame
        try:
            parsed = m.features_from_msg(after.msg).frame
        except m.MessageError as exc:
            assert "values for 30 points" in str(exc)
            kinds.append("mismatched-lengths")
            continue
        if len(parsed) == 0:
            assert not after.msg.channels
            kinds.append("empty")
            continue
        np.testing.assert_array_equal(parsed.ids, original.ids)
        np.testing.assert_array_equal(parsed.xy, original.xy)
        names = [c.name for c in after.msg.channels]
        kinds.append("unnamed" if not any(names) else "extra-channel")
        if any(names):
            assert channel_names(after.msg)[-1] == "response"
    assert kinds == ["empty", "unnamed", "extra-channel", "mismatched-lengths"] * 2


def test_time_jump_plays_the_bag_again_with_log_time_increasing(stream):
    faulty, (record,) = inject(stream, "time-jump")
    assert len(faulty) == 2 * len(stream)
    again = faulty[len(stream):]
    assert all(a.msg is b.msg and a.topic == b.topic for a, b in zip(again, stream))
    logs = [x.log_ns for x in faulty]
    assert logs == sorted(logs) and faulty[len(stream)].log_ns > stream[-1].log_ns
    assert record["jump_back_s"] == pytest.approx(4.0)
    assert record["log_shift_ns"] == faulty[len(stream)].log_ns - stream[0].log_ns


def test_time_jump_at_a_time_back_to_another(stream):
    faulty, (record,) = inject(stream, "time-jump:at=3,back=1")
    stamps = [seconds(x, stream) for x in faulty]
    jump = next(i for i in range(1, len(stamps)) if stamps[i] < stamps[i - 1] - 0.5)
    assert max(stamps[:jump]) == pytest.approx(3.0) and min(stamps[jump:]) == 1.0
    assert max(stamps[jump:]) == pytest.approx(4.0)
    assert (record["at_s"], record["back_s"]) == (pytest.approx(3.0), 1.0)
    with pytest.raises(ValueError, match="back .* must be before at"):
        inject(stream, "time-jump:at=1,back=2")


def test_imu_spike_adds_acc_for_its_duration(stream):
    faulty, (record,) = inject(stream, "imu-spike:at=2,duration=0.3,acc=60")
    assert record["messages"] == 60 and record["interval_s"] == [2.0, pytest.approx(2.3)]
    for before, after in zip(of_topic(stream, "/imu0"), of_topic(faulty, "/imu0")):
        delta = imu_values(after) - imu_values(before)
        inside = 2.0 <= seconds(before, stream) < 2.3
        np.testing.assert_allclose(delta, [0, 0, 0, 60, 60, 60] if inside else 0, atol=1e-9)


def test_faults_compose_in_order(stream):
    faulty, records = inject(stream, "outliers:fraction=0.1", "wrong-associations")
    assert [r["name"] for r in records] == ["outliers", "wrong-associations"]
    assert len(faulty) == len(stream)


# --------------------------------------------------------------------------- the command


def test_from_bag_cut_keeps_tf_static_and_groundtruth(tmp_path: Path, capsys):
    out = tmp_path / "cut"
    assert simulate([str(out), "--from-bag", str(BUNDLED), "--start-offset", "12",
                     "--duration", "3"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"wrote {out}: 3.0 s, 601 IMU, 60 feature frames, "
                           "601 ground-truth poses")
    summary, source = bag_summary(out), bag_summary(BUNDLED)
    assert {k: v.msgtype for k, v in summary.topics.items()} == TOPICS
    assert summary.topics["/tf_static"].count == 1
    assert summary.start_ns == source.start_ns + 12 * NS
    first = next(read_logged(out, ["/tf_static"]))
    assert first.log_ns == summary.start_ns
    (tf,) = m.transforms_from_msg(first.msg)
    np.testing.assert_allclose(tf.T_parent_child, CFG.T_BC, atol=1e-6)
    assert not (out / "faults.json").exists()


def test_fault_option_writes_faults_json(tmp_path: Path, capsys):
    out = tmp_path / "faulty"
    assert simulate([str(out), "--synthetic", "--duration", "4", "--seed", "5",
                     "--features-per-frame", "30", "--fault", "imu-gap:start=2,duration=0.5",
                     "--fault", "outliers:fraction=0.1,start=1"]) == 0
    assert capsys.readouterr().out.strip().endswith("faults: imu-gap, outliers")
    record = read_fault_record(out)
    assert record["seed"] == 5 and record["t0_ns"] == bag_summary(out).start_ns
    gap, outliers = record["faults"]
    assert gap["name"] == "imu-gap" and gap["interval_s"] == [2.0, 2.5]
    assert gap["removed"] == 100 and bag_summary(out).topics["/imu0"].count == 701
    assert outliers["params"] == {"fraction": 0.1, "start": 1.0, "duration": None}
    json.dumps(record)  # plain JSON


def test_same_seed_same_faulty_bag(tmp_path: Path):
    def content(name: str, seed: str) -> list[str]:
        assert simulate([str(tmp_path / name), "--from-bag", str(BUNDLED), "--duration", "2",
                         "--seed", seed, "--fault", "feature-nan:fraction=0.05"]) == 0
        return [f"{x.t_ns} {[(p.x, p.y) for p in x.msg.points]}"  # text: nan == nan
                for x in read_messages(tmp_path / name, ["/cam0/features"])]

    first = content("a", "1")
    assert first == content("b", "1")
    assert first != content("c", "2")


def test_reorder_is_undone_by_the_reader_and_kept_in_arrival_order(tmp_path: Path):
    out = tmp_path / "late"
    assert simulate([str(out), "--synthetic", "--duration", "3", "--features-per-frame", "20",
                     "--fault", "imu-reorder"]) == 0
    by_stamp = [x.t_ns for x in read_messages(out, ["/imu0"])]
    arrived = [x.t_ns for x in read_messages(out, ["/imu0"], arrival_order=True)]
    assert by_stamp == sorted(by_stamp) and sorted(arrived) == by_stamp
    late = sum(t < max(arrived[:i]) for i, t in enumerate(arrived) if i)
    assert late == read_fault_record(out)["faults"][0]["arrive_out_of_order"] > 0


def test_file_faults_damage_the_written_bag(tmp_path: Path):
    files = {}
    for name, fault in (("clean", None), ("truncated", "truncate:keep=0.6"),
                        ("corrupt", "corrupt:offset=0.5,length=4096")):
        bag = tmp_path / name / "bag"  # one bag name: MCAP files carry it
        argv = [str(bag), "--synthetic", "--duration", "2", "--no-imu-noise"]
        assert simulate(argv + (["--fault", fault] if fault else [])) == 0
        files[name] = (bag / "bag.mcap").read_bytes()
    clean = files["clean"]
    assert files["truncated"] == clean[:int(0.6 * len(clean))]
    start = len(clean) // 2
    damaged = files["corrupt"]
    assert damaged[start:start + 4096] == bytes(4096)
    assert damaged[:start] == clean[:start] and damaged[start + 4096:] == clean[start + 4096:]
    record = read_fault_record(tmp_path / "corrupt" / "bag")["faults"][0]
    assert record["zeroed"] == [start, start + 4096] and record["bytes"] == len(clean)


def test_unknown_fault_is_a_usage_error(tmp_path: Path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        simulate([str(tmp_path / "out"), "--synthetic", "--fault", "imu-fire"])
    assert exit_info.value.code == command.EXIT_UNUSABLE
    assert "unknown fault 'imu-fire'" in capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("argv, reason", [
    (["--from-bag", "does-not-exist"], "does-not-exist: no such file or directory"),
    (["--from-bag", str(BUNDLED), "--start-offset", "500"], "is past the bag's end"),
    (["--synthetic", "--duration", "2", "--fault", "time-jump:at=1,back=1.5"],
     "back (1.5 s) must be before at (1 s)"),
])
def test_bad_fault_input_is_one_line(tmp_path: Path, capsys, argv: list[str], reason: str):
    assert simulate([str(tmp_path / "out")] + argv) == command.EXIT_UNUSABLE
    err = capsys.readouterr().err.strip()
    assert reason in err and "\n" not in err
    assert not (tmp_path / "out").exists()
