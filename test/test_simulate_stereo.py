"""Stereo in the simulator (``simulate --stereo``): cam1 rows as a VINS-Fusion front-end
reports them (same id as cam0, ``camera_id`` 1), their geometry against the truth, the
cam0 rows left exactly as the monocular run makes them, the stereo faults, the bag read
back, and cam1 rows added to an existing bag (``--from-bag``)."""
from __future__ import annotations

import argparse
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from shared_data import euroc_sequence
from vio_backend.core.camera import CameraModel
from vio_backend.core.config import Config
from vio_backend.io import messages as m
from vio_backend.io.bag import bag_summary, read_messages
from vio_backend.sim import command
from vio_backend.sim.bag_maker import (STEREO_TOPICS, TOPICS, Recording, StreamMessage,
                                       bag_stream, recording_messages, synthetic_recording,
                                       write_stream)
from vio_backend.sim.faults import FaultContext, apply_stream_faults, parse_fault, stamp_of
from vio_backend.sim.features import StereoParams, SyntheticFrame, TrackParams
from vio_backend.sim.stereo import triangulate

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"
BUNDLED_STEREO = REPO / "bags" / "mh01_stereo_features"
NS = 10**9
CFG = Config()
TYPES = m.RosbagsTypes()
CAM0 = CameraModel.from_config(CFG)
CAM1 = CameraModel.from_config(CFG, camera=1)
T_BC0, T_BC1 = CFG.T_BC, CFG.camera_T_BC(1)
BASELINE = float(np.linalg.norm(T_BC1[:3, 3] - T_BC0[:3, 3]))


@lru_cache(maxsize=8)
def recording(pixel_noise: float = 0.0, outlier_fraction: float = 0.0,
              unmatched: float | None = 0.1, seconds: float = 4.0, seed: int = 2,
              tracks: int = 60) -> Recording:
    """A short synthetic recording; ``unmatched=None`` is the monocular one."""
    stereo = None if unmatched is None else StereoParams(unmatched)
    return synthetic_recording(CFG, TrackParams(target_per_frame=tracks,
                                                pixel_noise=pixel_noise,
                                                outlier_fraction=outlier_fraction),
                               seed, seconds, stereo=stereo)


def body_pose(rec: Recording, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """R_WB, p_WB at an image stamp (an IMU-rate ground-truth sample of the same stamp)."""
    pose = rec.groundtruth.interpolate(np.array([t_ns]))
    return pose.rotations()[0], pose.positions[0]


def in_camera(rec: Recording, frame: SyntheticFrame, T_BC: np.ndarray,
              landmark_ids: np.ndarray) -> np.ndarray:
    """Camera-frame points of landmarks, camera pose T_WC = T_WB · T_BC."""
    R_WB, p_WB = body_pose(rec, frame.t_ns)
    T_WB = np.eye(4)
    T_WB[:3, :3], T_WB[:3, 3] = R_WB, p_WB
    T_WC = T_WB @ T_BC
    return (rec.landmarks[landmark_ids] - T_WC[:3, 3]) @ T_WC[:3, :3]


def simulate(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return command.run(parser.parse_args(argv))


def inject(stream: list[StreamMessage], *faults: str, seed: int = 0
           ) -> tuple[list[StreamMessage], list[dict]]:
    ctx = FaultContext.from_config(TYPES, CFG, stream[0].log_ns)
    return apply_stream_faults(stream, [parse_fault(f) for f in faults], ctx, seed)


def features(stream: list[StreamMessage]) -> list[StreamMessage]:
    return [item for item in stream if item.topic == "/cam0/features"]


def decoded(item: StreamMessage) -> m.ParsedFeatures:
    return m.features_from_msg(item.msg)


def serialized(item: object) -> bytes:
    return bytes(TYPES.typestore.serialize_cdr(item.msg, item.msgtype))


# --------------------------------------------------------------------------- geometry


def test_cam1_rows_are_the_landmarks_seen_through_cam1() -> None:
    rec = recording()
    checked = 0
    for frame in rec.frames[::5]:
        cam1 = frame.of_camera(1)
        uv, valid = CAM1.project(in_camera(rec, frame, T_BC1, cam1.landmark_ids))
        assert valid.all() and CAM1.in_image(uv, 3.0).all()
        np.testing.assert_allclose(cam1.uv_true, uv, atol=1e-6)
        np.testing.assert_allclose(cam1.uv, uv, atol=1e-6)            # noise-free run
        np.testing.assert_allclose(cam1.xy, CAM1.undistort(cam1.uv), atol=1e-12)
        P = in_camera(rec, frame, T_BC1, cam1.landmark_ids)
        np.testing.assert_allclose(cam1.xy, P[:, :2] / P[:, 2:], atol=1e-6)
        # cam1's own model: cam0's would put the same pixels elsewhere
        assert np.abs(CAM0.undistort(cam1.uv) - cam1.xy).max() > 1e-3
        checked += len(cam1)
    assert checked > 500


def test_cam1_noise_and_outliers_are_its_own() -> None:
    rec = recording(pixel_noise=1.0)
    rows = [f.of_camera(1) for f in rec.frames]
    residual = np.concatenate([r.uv - r.uv_true for r in rows])
    assert residual.std() == pytest.approx(1.0, rel=0.05)
    assert abs(residual.mean()) < 0.05
    # independent of cam0's noise on the same landmark
    pairs = []
    for frame in rec.frames:
        zero, one = frame.of_camera(0), frame.of_camera(1)
        row = {int(t): k for k, t in enumerate(zero.ids)}
        k = [row[int(t)] for t in one.ids]
        pairs.append(np.column_stack([(zero.uv - zero.uv_true)[k, 0], (one.uv - one.uv_true)[:, 0]]))
    pairs = np.concatenate(pairs)
    assert abs(np.corrcoef(pairs.T)[0, 1]) < 0.05

    rec = recording(pixel_noise=1.0, outlier_fraction=0.05)
    flags = [(f.of_camera(0), f.of_camera(1)) for f in rec.frames]
    cam1_outlier = np.concatenate([one.outlier for _, one in flags])
    n = len(cam1_outlier)
    assert abs(cam1_outlier.mean() - 0.05) < 4 * np.sqrt(0.05 * 0.95 / n)
    both = sum(int(np.sum(zero.outlier[np.isin(zero.ids, one.ids[one.outlier])]))
               for zero, one in flags)
    assert both < 0.05 * cam1_outlier.sum() + 10  # chance coincidences only


def test_same_ids_across_cameras() -> None:
    rec = recording(pixel_noise=1.0, outlier_fraction=0.05)
    for frame in rec.frames:
        zero, one = frame.of_camera(0), frame.of_camera(1)
        assert len(set(zero.ids.tolist())) == len(zero) and len(set(one.ids.tolist())) == len(one)
        assert set(one.ids.tolist()) <= set(zero.ids.tolist())
        landmark = dict(zip(zero.ids.tolist(), zero.landmark_ids.tolist()))
        assert all(landmark[t] == lm for t, lm in zip(one.ids.tolist(), one.landmark_ids.tolist()))
        # each cam1 row right after the cam0 row of its id
        cams, ids = frame.camera_ids, frame.ids
        after = np.flatnonzero(cams == 1)
        assert np.all(cams[after - 1] == 0) and np.all(ids[after - 1] == ids[after])


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.3, 1.0])
def test_unmatched_fraction(fraction: float) -> None:
    rec = recording(unmatched=fraction)
    visible = matched = 0
    for frame in rec.frames:
        zero, one = frame.of_camera(0), frame.of_camera(1)
        uv, valid = CAM1.project(in_camera(rec, frame, T_BC1, zero.landmark_ids))
        seen = valid & CAM1.in_image(uv, 3.0)
        assert set(one.ids.tolist()) <= set(zero.ids[seen].tolist())
        visible += int(seen.sum())
        matched += len(one)
    assert visible > 4000
    missing = 1.0 - matched / visible
    assert abs(missing - fraction) <= 4 * np.sqrt(fraction * (1 - fraction) / visible) + 1e-12


def test_disparity_is_focal_times_baseline_over_depth() -> None:
    assert BASELINE == pytest.approx(0.110, abs=0.002)           # EuRoC's stereo baseline
    T_C0C1 = np.linalg.inv(T_BC0) @ T_BC1
    # cam1 sits 0.11 m along cam0's +x: a point appears at smaller x in cam1
    assert T_C0C1[0, 3] == pytest.approx(BASELINE, abs=0.002)
    rec = recording()
    focal = CAM0.K[0, 0]
    disparity, expected = [], []
    for frame in rec.frames[::4]:
        zero, one = frame.of_camera(0), frame.of_camera(1)
        row = {int(t): k for k, t in enumerate(zero.ids)}
        k = np.array([row[int(t)] for t in one.ids])
        z = in_camera(rec, frame, T_BC0, one.landmark_ids)[:, 2]
        # cam1's ray turned into cam0's orientation, so only the baseline separates them
        ray = np.column_stack([one.xy, np.ones(len(one))]) @ T_C0C1[:3, :3].T
        disparity.append(focal * (zero.xy[k, 0] - ray[:, 0] / ray[:, 2]))
        expected.append(focal * T_C0C1[0, 3] / z)
    disparity, expected = np.concatenate(disparity), np.concatenate(expected)
    assert len(disparity) > 1000 and expected.max() > 1.8 * expected.min()
    assert np.all(disparity > 0)
    np.testing.assert_allclose(disparity, expected, rtol=0.01, atol=0.05)
    slope = np.polyfit(expected / (focal * BASELINE), disparity, 1)[0]   # px per (1/m)
    assert slope == pytest.approx(focal * BASELINE, rel=0.01)


def test_velocities_per_camera() -> None:
    rec = recording()
    for previous, current in zip(rec.frames[40:60], rec.frames[41:61]):
        dt = (current.t_ns - previous.t_ns) / NS
        for camera in (0, 1):
            before = previous.of_camera(camera)
            now = current.of_camera(camera)
            last = dict(zip(before.ids.tolist(), before.xy))
            for track, xy, velocity in zip(now.ids.tolist(), now.xy, now.velocity):
                if track in last:
                    np.testing.assert_allclose(velocity, (xy - last[track]) / dt)
                else:
                    assert velocity.tolist() == [0.0, 0.0]
    assert np.all(rec.frames[0].velocity == 0.0)


# --------------------------------------------------------------------------- mono unchanged


def test_cam0_rows_are_the_monocular_rows() -> None:
    for noise, outliers in ((0.0, 0.0), (1.0, 0.05)):
        mono = recording(noise, outliers, unmatched=None)
        stereo = recording(noise, outliers)
        assert not mono.stereo and stereo.stereo
        np.testing.assert_array_equal(mono.imu_acc, stereo.imu_acc)
        np.testing.assert_array_equal(mono.landmarks, stereo.landmarks)
        assert len(mono.frames) == len(stereo.frames)
        for a, b in zip(mono.frames, stereo.frames):
            b0 = b.of_camera(0)
            for field in ("ids", "uv", "xy", "velocity", "landmark_ids", "uv_true", "outlier",
                          "camera_ids"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b0, field))
        assert sum(len(f.of_camera(1)) for f in stereo.frames) > 0


def test_cam0_messages_of_a_stereo_bag_are_the_monocular_ones(tmp_path: Path) -> None:
    argv = ["--synthetic", "--duration", "3", "--seed", "5", "--features-per-frame", "40",
            "--outlier-fraction", "0.05"]
    assert simulate([str(tmp_path / "mono")] + argv) == 0
    assert simulate([str(tmp_path / "stereo")] + argv + ["--stereo"]) == 0
    mono = list(read_messages(tmp_path / "mono", TOPICS))
    stereo = list(read_messages(tmp_path / "stereo", STEREO_TOPICS))
    assert [x.topic for x in stereo if x.topic != "/cam1/camera_info"] == [x.topic for x in mono]
    cam1_rows = 0
    stereo = iter(x for x in stereo if x.topic != "/cam1/camera_info")
    for a in mono:
        b = next(stereo)
        assert a.t_ns == b.t_ns
        if a.topic != "/cam0/features":
            if a.topic != "/tf_static":
                assert serialized(a) == serialized(b)
            continue
        cams = np.asarray(b.msg.channels[-1].values)
        assert b.msg.channels[-1].name == "camera_id"
        zero = np.flatnonzero(cams == 0)
        assert [(p.x, p.y, p.z) for p in a.msg.points] == [
            (p.x, p.y, p.z) for p in (b.msg.points[j] for j in zero)]
        assert [c.name for c in a.msg.channels] == [c.name for c in b.msg.channels]
        for ca, cb in zip(a.msg.channels, b.msg.channels):
            np.testing.assert_array_equal(ca.values, np.asarray(cb.values)[zero])
        cam1_rows += int(np.sum(cams == 1))
    assert cam1_rows > 1000


def test_euroc_segment_cam0_rows_unchanged(tmp_path: Path) -> None:
    folder = euroc_sequence("MH_01_easy")
    argv = ["--euroc", str(folder), "--start-offset", "50", "--duration", "2", "--seed", "1",
            "--outlier-fraction", "0.02"]
    assert simulate([str(tmp_path / "mono")] + argv) == 0
    assert simulate([str(tmp_path / "stereo")] + argv + ["--stereo"]) == 0
    mono = [decoded(x) for x in read_messages(tmp_path / "mono", ["/cam0/features"])]
    stereo = [decoded(x) for x in read_messages(tmp_path / "stereo", ["/cam0/features"])]
    assert len(mono) == len(stereo) == 40
    for a, b in zip(mono, stereo):
        zero = b.frame.camera_ids == 0
        np.testing.assert_array_equal(a.frame.ids, b.frame.ids[zero])
        np.testing.assert_array_equal(a.frame.xy, b.frame.xy[zero])
        np.testing.assert_array_equal(a.uv, b.uv[zero])
        assert 0.6 * len(a.frame) < np.sum(~zero) <= len(a.frame)


# --------------------------------------------------------------------------- the bag


def test_stereo_bag_round_trip(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "stereo"
    assert simulate([str(out), "--synthetic", "--duration", "3", "--seed", "3",
                     "--features-per-frame", "50", "--stereo", "--stereo-unmatched",
                     "0.2"]) == 0
    line = capsys.readouterr().out.strip()
    assert "61 feature frames (50.0 tracks/frame" in line and "cam1 " in line

    summary = bag_summary(out)
    assert {name: t.msgtype for name, t in summary.topics.items()} == STEREO_TOPICS
    counts = {name: t.count for name, t in summary.topics.items()}
    assert counts["/cam0/features"] == counts["/cam0/camera_info"] == 61
    assert counts["/cam1/camera_info"] == 61 and counts["/tf_static"] == 1

    messages = list(read_messages(out, STEREO_TOPICS))
    assert messages[0].topic == "/tf_static"
    transforms = {tf.child: tf for tf in m.transforms_from_msg(messages[0].msg)}
    assert set(transforms) == {"cam0", "cam1"}
    assert all(tf.parent == "imu0" for tf in transforms.values())
    np.testing.assert_allclose(transforms["cam0"].T_parent_child, T_BC0, atol=1e-6)
    np.testing.assert_allclose(transforms["cam1"].T_parent_child, T_BC1, atol=1e-6)

    infos = [x.msg for x in messages if x.topic == "/cam1/camera_info"]
    assert all(info.header.frame_id == "cam1" for info in infos)
    camera1 = m.camera_from_info(infos[0])
    np.testing.assert_allclose(camera1.K, CAM1.K)
    np.testing.assert_allclose(camera1.coefficients, CAM1.coefficients)
    stamps = [x.t_ns for x in messages if x.topic == "/cam0/features"]
    assert [x.t_ns for x in messages if x.topic == "/cam1/camera_info"] == stamps

    rows = unmatched = visible = 0
    for x in (x for x in messages if x.topic == "/cam0/features"):
        parsed = decoded(x)
        frame = parsed.frame
        assert parsed.dropped == 0 and x.msg.header.frame_id == "cam0"
        assert set(frame.camera_ids.tolist()) <= {0, 1}
        one = frame.camera_ids == 1
        assert set(frame.ids[one].tolist()) <= set(frame.ids[~one].tolist())
        np.testing.assert_allclose(camera1.undistort(parsed.uv[one]), frame.xy[one], atol=1e-6)
        np.testing.assert_allclose(CAM0.undistort(parsed.uv[~one]), frame.xy[~one], atol=1e-6)
        rows += int(one.sum())
        visible += int((~one).sum())
    unmatched = 1 - rows / visible
    assert 0.2 <= unmatched < 0.35      # 0.2 asked, plus the tracks cam1 does not see


def test_bad_stereo_options(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = str(tmp_path / "out")
    assert simulate([out, "--synthetic", "--duration", "1", "--stereo-unmatched", "0.2"]) == 2
    assert "--stereo-unmatched needs --stereo" in capsys.readouterr().err
    assert simulate([out, "--synthetic", "--duration", "1", "--stereo",
                     "--stereo-unmatched", "1.5"]) == 2
    assert "unmatched_fraction must be in [0, 1]" in capsys.readouterr().err
    config = tmp_path / "no_baseline.yaml"
    config.write_text("vio_backend:\n  ros__parameters:\n    camera1:\n      T_BC: "
                      f"{[float(v) for v in T_BC0.ravel()]}\n")
    assert simulate([out, "--synthetic", "--duration", "1", "--stereo", "--config",
                     str(config)]) == 2
    assert "a stereo rig needs a baseline" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- faults


@lru_cache(maxsize=2)
def stereo_stream() -> tuple[StreamMessage, ...]:
    return tuple(recording_messages(recording(), CFG, TYPES))


def test_blackout_of_one_camera_removes_only_its_rows() -> None:
    stream = list(stereo_stream())
    t0 = stream[0].log_ns
    for camera in (1, 0):
        faulty, (record,) = inject(stream, f"camera-blackout:start=1,duration=1,camera={camera}")
        assert record["interval_s"] == [1.0, 2.0]
        before, after = features(stream), features(faulty)
        assert len(before) == len(after) == 81
        assert len(faulty) == len(stream)   # no message lost, IMU and camera_info untouched
        removed = 0
        for a, b in zip(before, after):
            pa, pb = decoded(a), decoded(b)
            if 1.0 <= (stamp_of(a) - t0) / NS < 2.0:
                assert not np.any(pb.frame.camera_ids == camera)
                other = pa.frame.camera_ids != camera
                np.testing.assert_array_equal(pa.frame.ids[other], pb.frame.ids)
                np.testing.assert_array_equal(pa.frame.xy[other], pb.frame.xy)
                np.testing.assert_array_equal(pa.uv[other], pb.uv)
                removed += int(np.sum(~other))
            else:
                assert b.msg is a.msg
        assert removed == record["removed"] > 0 and record["messages"] == 20
    # without camera=: whole messages, as before
    faulty, (record,) = inject(stream, "camera-blackout:start=1,duration=1")
    assert record["removed"] == 20 and len(features(faulty)) == 61


def test_stereo_mismatches_are_inconsistent_with_the_cam0_depth() -> None:
    rec = recording()
    stream = list(stereo_stream())
    faulty, (record,) = inject(stream, "stereo-mismatches:fraction=0.1,min_px=5,max_px=40")
    cam1_rows = sum(len(f.of_camera(1)) for f in rec.frames)
    assert record["of"] == cam1_rows
    assert record["rows"] + record["skipped"] == round(0.1 * cam1_rows)
    assert record["skipped"] < 0.1 * record["rows"]
    T_C1C0 = np.linalg.inv(T_BC1) @ T_BC0
    E = _skew(T_C1C0[:3, 3]) @ T_C1C0[:3, :3]            # x1ᵀ E x0 = 0 on the epipolar line
    changed = unchanged = 0
    for frame, a, b in zip(rec.frames, features(stream), features(faulty)):
        pa, pb = decoded(a), decoded(b)
        np.testing.assert_array_equal(pa.frame.ids, pb.frame.ids)
        np.testing.assert_array_equal(pa.frame.camera_ids, pb.frame.camera_ids)
        moved = np.any(pa.frame.xy != pb.frame.xy, axis=1)
        assert not np.any(moved & (pa.frame.camera_ids == 0))
        zero = frame.of_camera(0)
        z_true = dict(zip(zero.ids.tolist(),
                          in_camera(rec, frame, T_BC0, zero.landmark_ids)[:, 2]))
        xy0 = dict(zip(zero.ids.tolist(), zero.xy))
        for j in np.flatnonzero(pb.frame.camera_ids == 1):
            track = int(pb.frame.ids[j])
            x0 = np.append(xy0[track], 1.0)
            x1 = np.append(pb.frame.xy[j], 1.0)
            assert abs(x1 @ E @ x0) < 1e-5                  # still on the epipolar line
            depth = _stereo_depth(x0, pb.frame.xy[j], T_C1C0)
            disparity_error = CAM1.K[0, 0] * BASELINE * abs(1 / depth - 1 / z_true[track])
            if moved[j]:
                assert 4.0 < disparity_error < 45.0
                np.testing.assert_allclose(CAM1.undistort(pb.uv[j:j + 1])[0], pb.frame.xy[j],
                                           atol=1e-5)
                changed += 1
            else:
                assert disparity_error < 0.1
                unchanged += 1
    assert changed == record["rows"] and unchanged > 5 * changed


def test_stereo_faults_parse_and_refuse() -> None:
    assert parse_fault("stereo-mismatches").params == {"fraction": 0.05, "min_px": 5.0,
                                                       "max_px": 40.0, "start": 0.0,
                                                       "duration": None}
    assert parse_fault("camera-blackout:start=1,duration=2,camera=1").params["camera"] == 1.0
    for text, reason in (("camera-blackout:start=1,duration=2,camera=0.5", "camera id"),
                         ("camera-blackout:start=1,duration=2,camera=-1", "camera id"),
                         ("stereo-mismatches:min_px=50", "must not exceed max_px=40"),
                         ("stereo-mismatches:max_px=0", "must be > 0")):
        with pytest.raises(ValueError, match=reason):
            parse_fault(text)


def test_stereo_faults_leave_a_monocular_bag_alone() -> None:
    mono = recording_messages(recording(unmatched=None), CFG, TYPES)
    faulty, (mismatch, blackout) = inject(mono, "stereo-mismatches",
                                          "camera-blackout:start=1,duration=1,camera=1")
    assert mismatch["of"] == mismatch["rows"] == 0 and blackout["removed"] == 0
    assert all(a.msg is b.msg for a, b in zip(mono, faulty))


def _pairs(parsed: m.ParsedFeatures) -> dict[int, tuple[tuple[float, ...], tuple[float, ...]]]:
    """id -> (cam0 point, cam1 point) of the ids with rows in both cameras."""
    frame = parsed.frame
    rows: dict[int, dict[int, tuple[float, ...]]] = {}
    for track, camera, xy in zip(frame.ids.tolist(), frame.camera_ids.tolist(), frame.xy):
        rows.setdefault(track, {})[camera] = tuple(xy.tolist())
    return {t: (r[0], r[1]) for t, r in rows.items() if 0 in r and 1 in r}


def test_wrong_associations_carry_cam1_rows_along() -> None:
    """The cam1 row of a point takes the id its cam0 row now has."""
    stream = list(stereo_stream())
    faulty, (record,) = inject(stream, "wrong-associations:fraction=0.2")
    assert record["cam1_rows"] > 0.6 * record["features"]
    for a, b in zip(features(stream), features(faulty)):
        pa, pb = decoded(a), decoded(b)
        assert sorted(_pairs(pa).values()) == sorted(_pairs(pb).values())
        assert len(_pairs(pb)) == np.sum(pb.frame.camera_ids == 1)


def test_track_switches_report_the_cam1_row_of_the_point_followed() -> None:
    stream = list(stereo_stream())
    faulty, (record,) = inject(stream, "track-switches:fraction=0.1,noise_px=0")
    assert record["switches"] > 50
    followers = 0
    for a, b in zip(features(stream), features(faulty)):
        before, after = _pairs(decoded(a)), _pairs(decoded(b))
        pb = decoded(b)
        left = set(pb.frame.ids[pb.frame.camera_ids == 0].tolist())
        assert set(pb.frame.ids[pb.frame.camera_ids == 1].tolist()) <= left
        for track, pair in after.items():
            assert pair in before.values()        # a real (cam0, cam1) pair of one point
            followers += before.get(track) != pair
    assert followers > 50


def test_outliers_in_cam1_rows_use_cam1s_model() -> None:
    stream = list(stereo_stream())
    faulty, (record,) = inject(stream, "outliers:fraction=0.2")
    moved = {0: 0, 1: 0}
    for a, b in zip(features(stream), features(faulty)):
        pa, pb = decoded(a), decoded(b)
        changed = np.any(pa.frame.xy != pb.frame.xy, axis=1)
        for camera, model in ((0, CAM0), (1, CAM1)):
            rows = changed & (pb.frame.camera_ids == camera)
            np.testing.assert_allclose(model.undistort(pb.uv[rows]), pb.frame.xy[rows],
                                       atol=1e-5)
            moved[camera] += int(rows.sum())
    assert moved[0] > 100 and moved[1] > 100 and sum(moved.values()) == record["features"]


def test_malformed_unnamed_stereo_message_keeps_the_camera_ids() -> None:
    """Unnamed channels of a stereo message: VINS-Fusion's six, not VINS-Mono's five."""
    stream = list(stereo_stream())
    faulty, _ = inject(stream, "malformed:fraction=0.2")
    unnamed = [x for x in features(faulty) if x.msg.channels and not x.msg.channels[0].name]
    assert unnamed and all(len(x.msg.channels) == 6 for x in unnamed)
    for x in unnamed:
        original = next(a for a in features(stream) if a.log_ns == x.log_ns)
        np.testing.assert_array_equal(decoded(x).frame.camera_ids,
                                      decoded(original).frame.camera_ids)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _stereo_depth(x0: np.ndarray, xy1: np.ndarray, T_C1C0: np.ndarray) -> float:
    """Depth in cam0 of the point on cam0's ray x0 that cam1 sees at xy1 (least squares)."""
    R, t = T_C1C0[:3, :3], T_C1C0[:3, 3]
    a = R @ x0
    # z1 · (xy1, 1) = z0 · a + t  ->  two equations in z0 after eliminating z1
    A = a[:2] - xy1 * a[2]
    b = xy1 * t[2] - t[:2]
    return float(A @ b / (A @ A))


# --------------------------------------------------------------------------- --from-bag


def test_triangulation_of_a_track() -> None:
    rec = recording(pixel_noise=0.0, seconds=8.0)      # 3 s at rest, then flying
    tracks: dict[int, list[tuple[int, np.ndarray]]] = {}
    landmark: dict[int, int] = {}
    for k, frame in enumerate(f.of_camera(0) for f in rec.frames):
        for track, xy, lm in zip(frame.ids.tolist(), frame.xy, frame.landmark_ids.tolist()):
            tracks.setdefault(track, []).append((k, xy))
            landmark[track] = lm
    poses = rec.groundtruth.interpolate(np.array([f.t_ns for f in rec.frames]))
    R_WC = poses.rotations() @ T_BC0[:3, :3]
    p_WC = poses.positions + poses.rotations() @ T_BC0[:3, 3]
    solved = 0
    for track, rows in tracks.items():
        if len(rows) < 10:
            continue
        ks = np.array([k for k, _ in rows])
        xy = np.array([p for _, p in rows])
        X = triangulate(R_WC[ks], p_WC[ks], xy, CAM0.K[0, 0])
        if X is None:
            continue
        np.testing.assert_allclose(X, rec.landmarks[landmark[track]], atol=1e-6)
        bad = xy.copy()
        bad[len(bad) // 2] += 0.2                        # an outlier row (about 90 px)
        np.testing.assert_allclose(triangulate(R_WC[ks], p_WC[ks], bad, CAM0.K[0, 0]),
                                   rec.landmarks[landmark[track]], atol=1e-6)
        solved += 1
    assert solved > 50
    # a rig at rest: every ray the same, nothing to triangulate
    k = np.zeros(5, dtype=int)
    assert triangulate(R_WC[k], p_WC[k], np.tile([[0.1, 0.2]], (5, 1)), CAM0.K[0, 0]) is None


def test_from_bag_adds_cam1_rows(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "stereo"
    argv = ["--from-bag", str(BUNDLED), "--start-offset", "40", "--duration", "3",
            "--seed", "1"]
    assert simulate([str(out)] + argv + ["--stereo", "--pixel-noise", "0"]) == 0
    line = capsys.readouterr().out.strip()
    assert "tracks triangulated" in line
    assert simulate([str(tmp_path / "mono")] + argv) == 0

    assert set(bag_summary(out).topics) == set(STEREO_TOPICS)
    source = list(read_messages(tmp_path / "mono", TOPICS))
    stereo = list(read_messages(out, STEREO_TOPICS))
    tf = [x for x in stereo if x.topic == "/tf_static"]
    assert len(tf) == 1
    assert {t.child for t in m.transforms_from_msg(tf[0].msg)} == {"cam0", "cam1"}
    gt = {x.t_ns: m.posestamped_to_pose(x.msg) for x in stereo if x.topic == "/groundtruth"}
    clouds = [(a, b) for a, b in zip((x for x in source if x.topic == "/cam0/features"),
                                     (x for x in stereo if x.topic == "/cam0/features"))]
    assert len(clouds) == 60
    assert sum(x.topic == "/cam1/camera_info" for x in stereo) == 60

    # cam0 rows as in the source; cam1 rows of a track all see one point, the one its cam0
    # rows triangulate to, at a depth that gives f·b/z of disparity
    seen: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    rows = 0
    for a, b in clouds:
        pa, pb = decoded(a), decoded(b)
        zero = pb.frame.camera_ids == 0
        np.testing.assert_array_equal(pa.frame.ids, pb.frame.ids[zero])
        np.testing.assert_array_equal(pa.frame.xy, pb.frame.xy[zero])
        np.testing.assert_array_equal(pa.uv, pb.uv[zero])
        np.testing.assert_array_equal(pa.velocity, pb.velocity[zero])
        one = ~zero
        assert set(pb.frame.ids[one].tolist()) <= set(pa.frame.ids.tolist())
        np.testing.assert_allclose(CAM1.undistort(pb.uv[one]), pb.frame.xy[one], atol=1e-5)
        pose = gt[a.t_ns]
        R_WB = m.quat_to_rot(pose.quat_xyzw)
        for track, xy in zip(pb.frame.ids[one].tolist(), pb.frame.xy[one]):
            seen.setdefault(track, []).append((R_WB, pose.position, xy))
        rows += int(one.sum())
    assert rows > 0.4 * sum(len(decoded(a).frame) for a, _ in clouds)
    agree = 0
    for track, views in seen.items():
        if len(views) < 5:
            continue
        R_WC = np.array([R @ T_BC1[:3, :3] for R, _, _ in views])
        p_WC = np.array([p + R @ T_BC1[:3, 3] for R, p, _ in views])
        xy = np.array([v[2] for v in views])
        X = triangulate(R_WC, p_WC, xy, CAM1.K[0, 0], gate_px=0.01, min_parallax_deg=0.1)
        agree += X is not None
    assert agree > 0.9 * sum(len(v) >= 5 for v in seen.values())


def test_from_bag_needs_ground_truth_and_a_monocular_bag(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    stereo = tmp_path / "stereo"
    assert simulate([str(stereo), "--from-bag", str(BUNDLED), "--start-offset", "40",
                     "--duration", "1", "--stereo"]) == 0
    capsys.readouterr()
    assert simulate([str(tmp_path / "again"), "--from-bag", str(stereo), "--stereo"]) == 2
    assert "already have rows of other cameras" in capsys.readouterr().err
    # a stereo bag cut and rewritten keeps cam1's topics
    assert simulate([str(tmp_path / "cut"), "--from-bag", str(stereo), "--duration",
                     "0.5"]) == 0
    assert "/cam1/camera_info" in bag_summary(tmp_path / "cut").topics

    no_gt = tmp_path / "no_gt"
    assert simulate([str(no_gt), "--synthetic", "--duration", "1", "--fault",
                     "camera-blackout:start=0,duration=0.01"]) == 0
    topics, stream = bag_stream(no_gt)
    topics.pop("/groundtruth")
    write_stream(tmp_path / "imu_and_features", [x for x in stream if x.topic != "/groundtruth"],
                 topics)
    assert simulate([str(tmp_path / "x"), "--from-bag", str(tmp_path / "imu_and_features"),
                     "--stereo"]) == 2
    assert "needs the bag's /groundtruth" in capsys.readouterr().err


def test_bundled_stereo_bag_is_the_monocular_one_with_cam1() -> None:
    """bags/mh01_stereo_features as bags/README.md describes it."""
    summary = bag_summary(BUNDLED_STEREO)
    assert {name: t.count for name, t in summary.topics.items()} == {
        "/imu0": 15201, "/cam0/features": 1520, "/cam0/camera_info": 1520,
        "/cam1/camera_info": 1520, "/tf_static": 1, "/groundtruth": 15201}
    assert (summary.start_ns, summary.end_ns) == (bag_summary(BUNDLED).start_ns,
                                                  bag_summary(BUNDLED).end_ns)
    mono = read_messages(BUNDLED, ["/cam0/features"])
    rows = 0
    for a, b in zip(mono, read_messages(BUNDLED_STEREO, ["/cam0/features"])):
        pa, pb = decoded(a), decoded(b)
        zero = pb.frame.camera_ids == 0
        assert a.t_ns == b.t_ns
        np.testing.assert_array_equal(pa.frame.ids, pb.frame.ids[zero])
        np.testing.assert_array_equal(pa.frame.xy, pb.frame.xy[zero])
        np.testing.assert_array_equal(pa.uv, pb.uv[zero])
        np.testing.assert_array_equal(pa.velocity, pb.velocity[zero])
        rows += int(np.sum(~zero))
    assert rows == 160246


def test_from_bag_leaves_messages_without_a_camera_layout_alone(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Empty clouds, unnamed VINS-Mono channels (no camera id) and malformed clouds stay as
    they were; the others get cam1 rows (an extra named channel copies its cam0 value)."""
    source = tmp_path / "malformed"
    assert simulate([str(source), "--synthetic", "--duration", "4", "--static-start", "0",
                     "--features-per-frame", "40", "--fault", "malformed:fraction=0.4"]) == 0
    capsys.readouterr()
    assert simulate([str(tmp_path / "stereo"), "--from-bag", str(source), "--stereo"]) == 0
    assert "16 feature frames left as they were" in capsys.readouterr().out
    before = list(read_messages(source, ["/cam0/features"]))
    after = list(read_messages(tmp_path / "stereo", ["/cam0/features"]))
    kinds = {"alone": 0, "stereo": 0}
    for a, b in zip(before, after):
        names = [c.name for c in a.msg.channels]
        lengths = {len(c.values) for c in a.msg.channels}
        if not a.msg.points or not any(names) or lengths != {len(a.msg.points)}:
            assert serialized(a) == serialized(b)
            kinds["alone"] += 1
            continue
        pb = decoded(b)
        assert np.any(pb.frame.camera_ids == 1)
        if "response" in names:
            assert [c.name for c in b.msg.channels] == names
        kinds["stereo"] += 1
    assert kinds == {"alone": 24, "stereo": 57}
