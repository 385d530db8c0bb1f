"""The node's logic without rclpy, on the bundled bag's messages: what is published, with
which stamps, frames and covariance; time jumps, resets, drops; diagnostics content."""
from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from vio_backend.core.camera import CameraModel
from vio_backend.core.config import Config
from vio_backend.core.covariance import ROS_FROM_GTSAM, odometry_covariances
from vio_backend.core.estimator import Estimator
from vio_backend.core.geometry import quat_to_rot
from vio_backend.core.types import TrackingState
from vio_backend.io import messages as m
from vio_backend.io.bag import read_messages
from vio_backend.io.inputs import InputAdapter
from vio_backend.ros.logic import (DIAGNOSTIC_NAME, IMU_SILENCE_WARN_S, ImuGapCounter,
                                   NodeLogic)

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
TYPES = m.RosbagsTypes(TYPESTORE)
TOPICS = {"/imu0": "sensor_msgs/msg/Imu", "/cam0/features": "sensor_msgs/msg/PointCloud"}
SECONDS = 30.0


def first_seconds(seconds: float) -> list[tuple[str, Any]]:
    out, t0 = [], None
    for topic, _, t_ns, msg in read_messages(BUNDLED, TOPICS):
        t0 = t_ns if t0 is None else t0
        if t_ns - t0 > seconds * 1e9:
            break
        out.append((topic, msg))
    return out


def feed(logic: NodeLogic, messages: list[tuple[str, Any]]) -> list[tuple[str, Any, Any]]:
    """(topic, input message, Publications) for every input."""
    record = []
    for topic, msg in messages:
        pubs = logic.on_imu(msg) if topic == "/imu0" else logic.on_features(msg)
        record.append((topic, msg, pubs))
    return record


def serializable(msg: Any) -> Any:
    """CDR round trip: the message is a well-formed instance of its ROS type."""
    data = TYPESTORE.serialize_cdr(msg, msg.__msgtype__)
    return TYPESTORE.deserialize_cdr(data, msg.__msgtype__)


@pytest.fixture(scope="module")
def messages() -> list[tuple[str, Any]]:
    return first_seconds(SECONDS)


@pytest.fixture(scope="module")
def run(messages):
    warnings: list[str] = []
    # a frozen wall clock: the 'no IMU data lately' check must not depend on test speed
    logic = NodeLogic(Config(), TYPES, warn=warnings.append, wall_clock=lambda: 0.0)
    return logic, feed(logic, messages), warnings


def test_keyframes_are_those_of_the_replay_path(messages, run):
    """The node drives the estimator exactly as the offline replay does."""
    logic, record, _ = run
    estimator = Estimator(Config())
    adapter = InputAdapter(estimator, warn=lambda _: None)
    outputs = []
    for topic, msg in messages:
        outputs += adapter.on_imu(msg) if topic == "/imu0" else adapter.on_features(msg)
    published = [odo for _, _, pubs in record for odo in pubs.odometry]
    assert len(outputs) > 40
    assert len(published) == len(outputs) == logic.estimator.stats.keyframes
    for odo, output in zip(published, outputs):
        reading = m.odometry_from_msg(odo)
        assert reading.t_ns == output.estimate.t_ns
        assert np.allclose(reading.position, output.estimate.p_WB, atol=1e-9)


def test_keyframe_odometry_stamps_frames_and_covariance(run):
    logic, record, _ = run
    for _, _, pubs in record:
        for odo in pubs.odometry:
            reading = m.odometry_from_msg(serializable(odo))
            assert (reading.frame_id, reading.child_frame_id) == ("odom", "base_link")
            for cov in (reading.pose_cov, reading.twist_cov):
                assert np.all(np.isfinite(cov))
                assert np.allclose(cov, cov.T)
                assert np.all(np.diag(cov) > 0)
    # Ordering: ROS [x y z roll pitch yaw] in odom axes from GTSAM's body [w; rho].
    est = logic.estimator.nav_estimate()
    odo = m.odometry_from_msg(logic.odometry(est))
    R = est.R_WB
    assert np.allclose(odo.pose_cov[:3, :3], R @ est.pose_cov[3:, 3:] @ R.T)
    assert np.allclose(odo.pose_cov[3:, 3:], R @ est.pose_cov[:3, :3] @ R.T)
    assert np.allclose(odo.pose_cov[:3, 3:], R @ est.pose_cov[3:, :3] @ R.T)
    assert list(ROS_FROM_GTSAM) == [3, 4, 5, 0, 1, 2]
    pose_cov, twist_cov = odometry_covariances(est, logic.estimator.gyro_rate_variance)
    assert np.allclose(odo.pose_cov, pose_cov) and np.allclose(odo.twist_cov, twist_cov)
    assert np.allclose(odo.linear, R.T @ est.v_W)  # twist in the body frame


def test_imu_odometry_and_tf_follow_every_imu_sample_after_start(run):
    _, record, _ = run
    imu = [(msg, pubs) for topic, msg, pubs in record if topic == "/imu0"]
    first = next(i for i, (_, pubs) in enumerate(imu) if pubs.imu_odometry is not None)
    stamps = []
    for msg, pubs in imu[first:]:
        t_ns = m.stamp_to_ns(msg.header.stamp)
        odo = m.odometry_from_msg(serializable(pubs.imu_odometry))
        assert odo.t_ns == t_ns  # the input's stamp, not the time of publication
        assert np.all(np.isfinite(odo.pose_cov)) and np.all(np.diag(odo.pose_cov) > 0)
        (tf,) = m.transforms_from_msg(serializable(pubs.tf))
        assert (tf.parent, tf.child, tf.t_ns) == ("odom", "base_link", t_ns)
        assert np.allclose(tf.T_parent_child[:3, 3], odo.position)
        assert np.allclose(tf.T_parent_child[:3, :3], quat_to_rot(odo.quat_xyzw), atol=1e-9)
        stamps.append(t_ns)
    assert len(stamps) > 0.9 * len(imu) and np.all(np.diff(stamps) > 0)
    for topic, msg, pubs in record:
        if topic != "/imu0":
            assert pubs.imu_odometry is None and pubs.tf is None


def test_path_holds_every_keyframe(run):
    logic, record, _ = run
    keyframe_stamps = [m.stamp_to_ns(o.header.stamp) for _, _, p in record for o in p.odometry]
    last_path = [p.path for _, _, p in record if p.path is not None][-1]
    poses = m.path_from_msg(serializable(last_path))
    assert [p.t_ns for p in poses] == keyframe_stamps
    assert m.stamp_to_ns(last_path.header.stamp) == keyframe_stamps[-1]
    assert last_path.header.frame_id == "odom" and all(p.frame_id == "odom" for p in poses)


def test_diagnostics_content(run):
    logic, record, _ = run
    msg = serializable(logic.diagnostics())
    (report,) = m.diagnostics_from_msg(msg)
    values = dict(report.values)
    est = logic.estimator
    assert report.name == DIAGNOSTIC_NAME
    assert m.stamp_to_ns(msg.header.stamp) == max(m.stamp_to_ns(r[1].header.stamp)
                                                   for r in record)
    assert values["state"] == est.state.value and values["reason"] == est.reason
    assert int(values["keyframes"]) == est.stats.keyframes
    assert int(values["tracked_features"]) == est.stats.tracks_in_graph
    assert 0 < int(values["window_size"]) <= est.stats.keyframes
    assert int(values["window_size"]) == est.window_size
    assert float(values["last_solve_ms"]) > 0
    assert int(values["imu_messages"]) == sum(1 for r in record if r[0] == "/imu0")
    assert values["imu_samples_missing"] == "0" and values["time_jumps"] == "0"
    assert values["input_queue_depth"] == "800" and values["backend"] == "fixed_lag"
    assert values["imu_gaps_bridged"] == str(est.stats.imu_gaps - est.stats.imu_gap_restarts)
    assert values["imu_gap_restarts"] == str(est.stats.imu_gap_restarts)
    assert int(values["outliers_rejected"]) == est.stats.outliers_rejected > 0
    assert int(values["tracks_cut"]) == est.stats.tracks_cut
    assert int(values["tracks_low_parallax"]) == est.stats.tracks_low_parallax
    assert int(values["features_duplicate"]) == est.stats.features_duplicate
    assert int(values["solves_regularized"]) == est.stats.solves_regularized
    assert values["extrinsic_check"] == (est.stats.extrinsic_check or
                                         "not judged yet (the rig has not turned enough)")
    for key in ("solver_failures", "imu_refused", "features_dropped",
                "middleware_messages_lost", "imu_out_of_order_dropped"):
        assert key in values
    assert report.level == {"tracking": 0, "initializing": 1, "waiting for rest": 1,
                            "recovering": 2, "lost": 2}[est.state.value]


def fresh(**cfg: Any) -> tuple[NodeLogic, list[str], list[float]]:
    warnings: list[str] = []
    now = [100.0]
    logic = NodeLogic(Config(cfg), TYPES, warn=warnings.append, wall_clock=lambda: now[0])
    return logic, warnings, now


@pytest.mark.parametrize("state, level", [
    (TrackingState.TRACKING, 0), (TrackingState.WAITING_FOR_REST, 1),
    (TrackingState.INITIALIZING, 1), (TrackingState.RECOVERING, 2), (TrackingState.LOST, 2)])
def test_diagnostic_level_follows_the_state(state, level):
    logic, _, _ = fresh()
    logic.estimator.state, logic.estimator.reason = state, "because"
    report = logic.report()
    assert report.level == level
    assert report.message == ("tracking" if level == 0 else f"{state.value}: because")


def test_no_data_yet_is_a_warning_that_says_why():
    logic, _, _ = fresh()
    report = logic.report()
    assert report.level == 1 and "no IMU data yet" in report.message


def test_diagnostics_are_stamped_with_the_clock_then_with_the_newest_data(messages):
    logic, _, _ = fresh()
    clock_ns = 1_700_000_000_123_456_789
    before = serializable(logic.diagnostics(clock_ns))
    assert m.stamp_to_ns(before.header.stamp) == clock_ns  # was zero before any data
    fed = messages[:50]
    for topic, msg in fed:
        logic.on_imu(msg) if topic == "/imu0" else logic.on_features(msg)
    newest = max(m.stamp_to_ns(msg.header.stamp) for _, msg in fed)
    after = serializable(logic.diagnostics(clock_ns))
    assert m.stamp_to_ns(after.header.stamp) == newest > 0
    assert m.stamp_to_ns(serializable(logic.diagnostics()).header.stamp) == newest


def test_missing_imu_samples_are_counted_and_raise_a_warning(messages):
    logic, _, _ = fresh()
    imu = [msg for topic, msg in messages if topic == "/imu0"][:600]
    kept = imu[:300] + imu[310:]  # 10 samples lost
    for msg in kept:
        logic.on_imu(msg)
    assert (logic.gaps.gaps, logic.gaps.missing) == (1, 10)
    logic.estimator.state = TrackingState.TRACKING
    report = logic.report()
    assert report.level == 1 and "10 IMU samples missing" in report.message
    assert dict(report.values)["imu_samples_missing"] == "10"
    assert float(dict(report.values)["imu_largest_gap_ms"]) == pytest.approx(55.0, abs=0.5)
    assert logic.report().level == 0  # nothing new since the last report


def test_gap_counter():
    gaps = ImuGapCounter(200.0)
    t = 0
    for step in (5, 5, 7, 5, 10, 5, 30, 5, 5):  # ms
        t += step * 1_000_000
        gaps.observe(t)
    assert (gaps.gaps, gaps.missing) == (2, 1 + 5)  # 10 ms: 1 missing; 30 ms: 5
    gaps.observe(t - 5_000_000)  # late sample: not a gap, not a step back
    assert gaps.missing == 6
    gaps.restart()
    gaps.observe(1)
    assert gaps.missing == 6


def test_silence_on_the_imu_topic_is_reported(messages):
    logic, _, now = fresh()
    logic.on_imu(messages[0][1])
    logic.estimator.state = TrackingState.TRACKING
    assert logic.report().level == 0
    now[0] += IMU_SILENCE_WARN_S + 3
    report = logic.report()
    assert report.level == 1 and report.message.startswith("no IMU data for 5 s")


def test_time_jump_back_resets_and_clears_the_path(messages):
    logic, warnings, _ = fresh()
    segment = [mm for mm in messages if m.stamp_to_ns(mm[1].header.stamp)
               < m.stamp_to_ns(messages[0][1].header.stamp) + 8_000_000_000]
    first = feed(logic, segment)
    assert any(p.odometry for _, _, p in first)
    again = feed(logic, segment[:50])  # the bag restarted
    jump = next(p for topic, _, p in again if topic == "/imu0")
    assert jump.path is not None and len(jump.path.poses) == 0
    assert m.stamp_to_ns(jump.path.header.stamp) == m.stamp_to_ns(segment[0][1].header.stamp)
    assert any("time jumped back" in w for w in warnings)
    assert any("path is cleared" in w for w in warnings)
    values = dict(logic.report().values)
    assert values["time_jumps"] == "1" and values["resets"] == "1"
    assert values["imu_samples_missing"] == "0"
    assert logic.estimator.state == TrackingState.WAITING_FOR_REST


def test_reset_request(messages):
    logic, _, _ = fresh()
    feed(logic, messages[:800])
    assert logic.estimator.latest is not None
    pubs = logic.reset("reset requested via ~/reset")
    assert pubs.path is not None and len(pubs.path.poses) == 0
    assert logic.estimator.state == TrackingState.WAITING_FOR_REST
    assert logic.estimator.reason == "reset requested via ~/reset"
    assert logic.estimator.imu_estimate() is None


def test_static_transform_of_the_imu_frame():
    logic, _, _ = fresh()
    (tf,) = m.transforms_from_msg(serializable(logic.static_transforms()))
    assert (tf.parent, tf.child) == ("base_link", "imu0")
    assert np.allclose(tf.T_parent_child, np.eye(4))
    assert fresh(**{"frames.imu": ""})[0].static_transforms() is None
    assert fresh(**{"frames.imu": "base_link"})[0].static_transforms() is None


def test_frames_come_from_the_parameters(messages):
    logic, _, _ = fresh(**{"frames.odom": "map_vio", "frames.base_link": "body"})
    record = feed(logic, messages[:900])
    odo = next(o for _, _, p in record for o in p.odometry)
    assert (odo.header.frame_id, odo.child_frame_id) == ("map_vio", "body")


def test_run_time_parameters(messages):
    logic, _, _ = fresh()
    assert logic.apply_parameters({"frames.publish_tf": False, "use_sim_time": True}) is None
    assert logic.apply_parameters({"node.path_max_poses": 3}) is None
    reason = logic.apply_parameters({"imu.gravity": 9.7})
    assert reason is not None and "imu.gravity" in reason and "read-only" in reason
    record = feed(logic, messages[:2000])
    assert all(p.tf is None for _, _, p in record)
    assert any(p.imu_odometry is not None for _, _, p in record)
    paths = [p.path for _, _, p in record if p.path is not None]
    assert len(paths[-1].poses) == 3


def test_middleware_events_are_counted():
    logic, _, _ = fresh()
    text = logic.on_message_lost("imu0", 4)
    assert "lost 4" in text
    assert "RELIABILITY" in logic.on_incompatible_qos("imu0", "RELIABILITY")
    values = dict(logic.report().values)
    assert values["middleware_messages_lost"] == "4" and values["incompatible_qos_events"] == "1"


def test_raw_pixel_tracks_through_the_node(messages):
    """The node hands raw-pixel tracks to the same adapter: with features.raw_pixels and
    a camera_info the keyframes are those of the normalized tracks."""
    info = next(msg for _, _, _, msg in read_messages(BUNDLED, ["/cam0/camera_info"]))
    logic, _, _ = fresh(**{"features.raw_pixels": True})
    assert logic.adapter.wants_camera_info
    logic.on_camera_info(info)
    assert logic.adapter.camera_source == "camera_info"
    segment = list(itertools.islice(messages, 1500))
    raw = [o for _, _, p in feed(logic, segment) for o in p.odometry]
    plain_logic, _, _ = fresh()
    plain = [o for _, _, p in feed(plain_logic, segment) for o in p.odometry]
    assert [m.stamp_to_ns(o.header.stamp) for o in raw] == \
        [m.stamp_to_ns(o.header.stamp) for o in plain]


def test_window_size_is_the_fixed_lag_window(messages):
    logic, _, _ = fresh(backend="fixed_lag")
    feed(logic, messages)
    values = dict(logic.report().values)
    assert values["backend"] == "fixed_lag"
    assert 0 < int(values["window_size"]) < int(values["keyframes"])


def test_stereo_camera_info_is_subscribed_and_routed_per_camera(messages):
    """With cameras.count 2 and raw pixels the node subscribes cam1/camera_info too; a
    message on it replaces cam1's model only, and diagnostics say where each came from."""
    stereo_raw = {"cameras.count": 2, "features.raw_pixels": True}
    logic, _, _ = fresh(**stereo_raw)
    assert logic.camera_info_subscriptions() == [("cam0/camera_info", 0),
                                                 ("cam1/camera_info", 1)]
    assert fresh(**{"features.raw_pixels": True})[0].camera_info_subscriptions() == \
        [("cam0/camera_info", 0)]
    assert fresh(**{"cameras.count": 2})[0].camera_info_subscriptions() == []
    assert fresh(**stereo_raw, **{"features.use_camera_info": False})[0] \
        .camera_info_subscriptions() == []

    frames: list = []
    add_features = logic.estimator.add_features
    logic.estimator.add_features = lambda f: frames.append(f) or add_features(f)
    info0 = next(msg for _, _, _, msg in read_messages(BUNDLED, ["/cam0/camera_info"]))
    cam1 = CameraModel.from_config(logic.cfg, 1)
    other1 = CameraModel(cam1.K * [[1.1], [1.1], [1.0]], "radtan", cam1.coefficients,
                         cam1.resolution)
    logic.on_camera_info(serializable(info0), 0)
    logic.on_camera_info(serializable(m.camera_info_msg(TYPES, other1, 0, "cam1")), 1)
    values = dict(logic.report().values)
    assert (values["cam0_intrinsics"], values["cam1_intrinsics"]) == ("camera_info",) * 2
    assert logic.adapter.counters.camera_info_messages == 2

    # a stereo pair: every cam0 row again as cam1, with the same pixels
    cloud = next(msg for topic, msg in messages if topic == "/cam0/features")
    parsed = m.features_from_msg(cloud)
    n = len(parsed.frame)
    pair = m.FeatureFrame(parsed.frame.t_ns, np.r_[parsed.frame.ids, parsed.frame.ids],
                          np.r_[parsed.frame.xy, parsed.frame.xy], np.repeat([0, 1], n))
    logic.on_features(serializable(m.features_to_msg(TYPES, pair,
                                                     uv=np.r_[parsed.uv, parsed.uv])))
    (frame,) = frames
    assert frame.camera_ids.tolist() == [0] * n + [1] * n
    uv = parsed.uv.astype(np.float32).astype(float)
    assert np.allclose(frame.xy[:n], m.camera_from_info(info0).undistort(uv), atol=1e-12)
    assert np.allclose(frame.xy[n:], other1.undistort(uv), atol=1e-12)
    assert values["features_other_camera"] == "0"
    mono = dict(fresh()[0].report().values)
    assert mono["cam0_intrinsics"] == "configured" and "cam1_intrinsics" not in mono
