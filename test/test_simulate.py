"""Simulator core (core/simulate.py) and the pty link (links/pty_sim.py)."""
from __future__ import annotations

import binascii
import struct
import time

import numpy as np
import pytest
import serial
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation
from tinyos3.tos import ActiveMessage

from wimu_ros.core import frames, shimmer
from wimu_ros.core import simulate as sim
from wimu_ros.links.pty_sim import PtySimulator

DEG = np.pi / 180


def oracle_deframe(data: bytes) -> tuple[list[bytes], int]:
    """Independent deframer: split on 7E, unescape, check CRC-16/XMODEM.

    Returns (good packets = dispatch + AM header + payload, number of bad chunks).
    """
    good, bad = [], 0
    for chunk in data.split(b'\x7e'):
        if not chunk:
            continue
        out, esc = bytearray(), False
        for b in chunk:
            if esc:
                out.append(b ^ 0x20)
                esc = False
            elif b == 0x7D:
                esc = True
            else:
                out.append(b)
        body, crc = bytes(out[:-2]), out[-2] | (out[-1] << 8)
        if binascii.crc_hqx(body, 0) == crc and body[0] == 0x45:
            good.append(body[1:])
        else:
            bad += 1
    return good, bad


def am_fields(packet: bytes) -> ActiveMessage:
    """Parse dispatch + AM header + payload with tinyos3 (second implementation)."""
    assert packet[0] == 0x00
    return ActiveMessage(list(packet[1:]))


# ---------------------------------------------------------------- truth and kinematics

@pytest.mark.parametrize('name', sim.PROTOCOLS)
def test_rotations_reproduce_the_truth_angles(name):
    heading = 0.3
    tr = sim.protocol(name, duration=30.0, rate_hz=10.0, heading=heading)
    p, y, r = frames.angles_from_rotation(tr.R_upper)
    np.testing.assert_allclose(p, tr.angles[:, 0], atol=1e-9)
    np.testing.assert_allclose(frames.wrap_pi(y - heading - tr.angles[:, 1]), 0, atol=1e-9)
    np.testing.assert_allclose(frames.wrap_pi(r - tr.angles[:, 2]), 0, atol=1e-9)
    f, s = frames.elbow_from_rotations(tr.R_upper, tr.R_forearm)
    np.testing.assert_allclose(f, tr.angles[:, 3], atol=1e-9)
    np.testing.assert_allclose(s, tr.angles[:, 4], atol=1e-9)
    # both sensors keep well away from the pitch singularity of the paper's formulas
    for R in (tr.R_upper, tr.R_forearm):
        assert np.min(np.sin(frames.angles_from_rotation(R)[0])) > np.sin(19 * DEG)


@pytest.mark.parametrize('name,idx,lo,hi', [('elevation', 0, 20, 160), ('direction', 1, -60, 60),
                                            ('rotation', 2, -60, 60), ('flexion', 3, 10, 140),
                                            ('pronation', 4, -70, 70)])
def test_sweep_covers_its_range_and_holds_the_rest(name, idx, lo, hi):
    tr = sim.protocol(name, rate_hz=50.0)
    assert tr.t[-1] == pytest.approx(3 * 20.0 - 0.02)  # three 20 s sweeps by default
    a = np.degrees(tr.angles)
    assert a[0, idx] == pytest.approx(lo)
    assert a[:, idx].min() == pytest.approx(lo, abs=1e-6)
    assert a[:, idx].max() == pytest.approx(hi, abs=1e-3)
    held = np.delete(a, idx, axis=1)
    np.testing.assert_allclose(held, held[:1].repeat(len(a), 0), atol=1e-12)
    rate = np.abs(np.diff(a[:, idx])) * 50.0
    assert 15.0 < rate.max() < 30.0  # slow: ~10 s each way


@pytest.mark.parametrize('speed', sim.SPEEDS)
def test_cycle_runs_every_sweep_smoothly_and_loops(speed):
    traj = sim.ArmTrajectory('cycle', speed)
    assert traj.default_duration == traj.period
    dt = 1e-3
    t = np.arange(-0.5, traj.period + 0.5, dt)
    a = np.degrees(traj.angles(t))
    rate = np.abs(np.diff(a, axis=0)).max() / dt  # continuous: no jump between pieces
    assert rate < (30.0 if speed == 'slow' else 361.0)
    np.testing.assert_allclose(traj.angles(0.0), traj.angles(traj.period), atol=1e-12)
    # one full sweep of each protocol in turn, exactly that protocol's trajectory
    begin = 0.0
    for name in sim.SWEEP_PROTOCOLS:
        piece = sim.ArmTrajectory(name, speed, start_rest=0.0)
        begin += sim.CYCLE_TRANSITION[speed]
        local = np.linspace(0.0, piece.period, 50, endpoint=False)
        np.testing.assert_allclose(traj.angles(begin + local), piece.angles(local), atol=1e-12)
        begin += piece.period
    assert begin == pytest.approx(traj.period)


def test_left_arm_mirrors_the_right():
    r = sim.protocol('free', duration=10.0, rate_hz=5.0)
    left = sim.protocol('free', duration=10.0, rate_hz=5.0, side='left')
    np.testing.assert_allclose(left.angles, r.angles * [1, -1, -1, 1, -1], atol=1e-12)


def test_specific_force_at_rest_is_gravity_in_the_sensor_frame():
    s = sim.simulate_session('static', duration=2.0, rate_hz=10.0)
    for nid, si in s.truth_si.items():
        expect = np.einsum('nji,j->ni', si.R, [0.0, 0.0, frames.G0])
        np.testing.assert_allclose(si.accel, expect, atol=1e-6)
        np.testing.assert_allclose(si.gyro, 0.0, atol=1e-9)
    # forearm horizontal pointing west, elbow flexed 90 deg, upper arm forwards
    np.testing.assert_allclose(s.truth_si[2].R[0][:, 0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(s.truth_si[1].R[0][:, 0], [0, 1, 0], atol=1e-12)


def test_elevation_acceleration_matches_circular_motion():
    """Pure rotation about the shoulder: a_x = -r w^2, |a| = r sqrt(w^4 + w'^2)."""
    traj = sim.ArmTrajectory('elevation', 'fast', start_rest=0.0)
    arm = sim.Arm()
    t = np.linspace(0.0, traj.period, 200)
    R, _, omega, f = sim.segment_motion(traj, arm, 'upper_arm', t)
    A = 70 * DEG
    k = 2 * np.pi / traj.period
    w = A * k * np.sin(k * t)
    wdot = A * k * k * np.cos(k * t)
    a_body = f - np.einsum('nji,j->ni', R, [0.0, 0.0, frames.G0])
    np.testing.assert_allclose(a_body[:, 0], -arm.upper_sensor * w ** 2, atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(a_body, axis=1),
                               arm.upper_sensor * np.sqrt(w ** 4 + wdot ** 2), atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(omega, axis=1), np.abs(w), atol=1e-4)


@pytest.mark.parametrize('name,speed', [('free', 'slow'), ('free', 'fast'), ('pronation', 'fast')])
def test_gyro_integrates_back_to_the_rotation(name, speed):
    traj = sim.ArmTrajectory(name, speed)
    dt = 1e-3
    t = np.arange(0.0, min(traj.period, 10.0), dt)
    for segment in sim.SEGMENTS:
        R, _, omega, _ = sim.segment_motion(traj, sim.Arm(), segment, t)
        step = Rotation.from_rotvec(0.5 * (omega[:-1] + omega[1:]) * dt)
        q = Rotation.from_matrix(R[0])
        for s in step:
            q = q * s
        err = (q.inv() * Rotation.from_matrix(R[-1])).magnitude()
        assert err < 1e-3 * DEG * len(t) * dt + 1e-4, (segment, np.degrees(err))


@pytest.mark.parametrize('name', ['elevation', 'free'])
def test_fast_protocols_start_at_rest_then_speed_up_smoothly(name):
    rest, blend = sim.START_REST['fast'], sim.START_BLEND
    traj = sim.ArmTrajectory(name, 'fast')
    moving = sim.ArmTrajectory(name, 'fast', start_rest=0.0)
    assert traj.start_rest == rest == 3.0 and sim.ArmTrajectory(name, 'slow').start_rest == 0.0
    n_periods = 1 if name == 'free' else sim.SWEEPS_PER_SESSION
    assert traj.default_duration == pytest.approx(rest + blend / 2 + n_periods * moving.period)
    # held still at the start posture, then the same motion delayed by rest + blend / 2
    t = np.arange(0.0, rest, 0.01)
    np.testing.assert_array_equal(traj.angles(t), np.broadcast_to(moving.angles(0.0), (len(t), 5)))
    later = np.linspace(rest + blend, traj.default_duration, 300)
    np.testing.assert_allclose(traj.angles(later), moving.angles(later - rest - blend / 2), atol=1e-12)
    # rate and acceleration rise from zero: no jump anywhere (gyro at rest reads 0)
    s = sim.simulate_session(name, rest + 2 * blend, rate_hz=200.0, gyro=True, speed='fast')
    for v in s.truth_si.values():
        w = np.linalg.norm(v.gyro, axis=1)
        assert np.all(w[s.t < rest] < 1e-9)
        assert np.max(np.abs(np.diff(w))) < 0.25  # rad/s per 5 ms; full speed is 6.3 rad/s
    dt = 1e-3
    tt = np.arange(rest - 0.05, rest + 0.05, dt)
    acc = np.diff(traj.angles(tt), 2, axis=0) / dt ** 2
    assert np.abs(acc).max() < 0.5 * np.abs(np.diff(moving.angles(tt - rest), 2, axis=0) / dt ** 2).max()
    # cycle and static have no start rest; a bad value names the parameter
    assert sim.ArmTrajectory('cycle', 'fast').start_rest == 0.0
    with pytest.raises(ValueError, match='start_rest'):
        sim.ArmTrajectory(name, 'fast', start_rest=-1.0)


def test_fast_protocols_reach_360_deg_s_and_2g_slow_ones_stay_gentle():
    s = sim.simulate_session('elevation', rate_hz=100.0, speed='fast', gyro=True)
    peak_rate = max(np.degrees(np.linalg.norm(v.gyro, axis=1)).max() for v in s.truth_si.values())
    peak_g = max(np.linalg.norm(v.accel, axis=1).max() for v in s.truth_si.values()) / frames.G0
    assert 355 < peak_rate < 365
    assert 1.9 < peak_g < 2.1
    assert all(x.accel_model is shimmer.ACCEL_6G for x in s.sensors)
    for name in ('direction', 'rotation', 'flexion', 'pronation', 'free'):
        fast = sim.simulate_session(name, rate_hz=100.0, speed='fast', gyro=True)
        rate = max(np.linalg.norm(v.gyro, axis=1).max() for v in fast.truth_si.values())
        assert np.degrees(rate) == pytest.approx(360.0, abs=5.0), name
        slow = sim.simulate_session(name, duration=40.0, rate_hz=5.0, gyro=True)
        rate = max(np.linalg.norm(v.gyro, axis=1).max() for v in slow.truth_si.values())
        assert np.degrees(rate) < 30.0, name
    # gyro counts at 360 deg/s stay inside the 12-bit range
    assert all(0 < r.gyro.min() and r.gyro.max() < 4095 for r in s.raw.values())


# ---------------------------------------------------------------- sensor model

def test_counts_decode_back_to_si_within_noise():
    s = sim.simulate_session('free', duration=60.0, rate_hz=50.0, gyro=True, seed=3)
    for x in s.sensors:
        M = x.misalignment
        assert np.degrees(Rotation.from_matrix(M).magnitude()) == pytest.approx(1.0)
        si, raw = s.truth_si[x.node_id], s.raw[x.node_id]
        for model, counts, truth, noise in ((x.accel_model, raw.accel, si.accel, 2.0),
                                            (shimmer.MAG, raw.mag, si.mag, 2.0),
                                            (shimmer.GYRO, raw.gyro, si.gyro, 1.0)):
            assert counts.dtype.kind == 'i'
            decoded = model.to_si(counts)
            # undo the misalignment, then the residual is noise + quantisation, in counts
            resid = (decoded @ M - truth) * model.sensitivity[0]
            std = np.sqrt(noise ** 2 + 1 / 12)
            assert np.abs(resid.mean(axis=0)).max() < 0.1
            np.testing.assert_allclose(resid.std(axis=0), std, rtol=0.06)
            # without undoing it the axes are 1 deg off
            if model is not shimmer.GYRO:
                cos = np.einsum('ni,ni->n', decoded, truth) / np.linalg.norm(decoded, axis=1) \
                    / np.linalg.norm(truth, axis=1)
                assert 0.3 < np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))) < 1.3
    assert not np.allclose(s.sensors[0].misalignment, s.sensors[1].misalignment)


def test_counts_clip_to_the_12_bit_range():
    # a channel too sensitive for gravity saturates at 0 / 4095 instead of wrapping
    hot = shimmer.ChannelModel(np.full(3, 2048.0), np.full(3, 300.0), shimmer.ACCEL_1_5G.alignment)
    sensors = [sim.SensorSim(1, 'upper_arm', 'upper_arm', accel_model=hot, accel_noise=0.0)]
    s = sim.simulate_session('static', duration=1.0, rate_hz=10.0, sensors=sensors)
    # upper arm forwards, turned -90 deg: its y axis points up, specific force +G0 on y
    np.testing.assert_allclose(s.truth_si[1].accel[0], [0, frames.G0, 0], atol=1e-9)
    acc = s.raw[1].accel
    assert acc[:, 1].max() == 0  # chip y is -sensor y: 2048 - 300 * 9.8 < 0
    assert 0 < acc[:, 0].min() and acc[:, 2].max() < 4095


def test_magnetic_field_and_disturbance():
    strength = 45e-6
    box = sim.Disturbance(1.0, 2.0, field=(20e-6, 0.0, 0.0), node_ids=(2,))
    s = sim.simulate_session('static', duration=3.0, rate_hz=10.0, disturbance=box)
    B = frames.earth_field(41 * DEG, strength)
    for nid, si in s.truth_si.items():
        world = np.einsum('nij,nj->ni', si.R, si.mag)
        inside = (s.t >= 1.0) & (s.t < 2.0) & (nid == 2)
        np.testing.assert_allclose(world[~inside], np.tile(B, ((~inside).sum(), 1)), atol=1e-15)
        np.testing.assert_allclose(world[inside], np.tile(B + [20e-6, 0, 0], (inside.sum(), 1)), atol=1e-15)
    # a dipole on the sensor's axis adds mu0/4pi * 2 m / r^3 along that axis
    R_u, R_f = sim.ArmTrajectory('static').rotations(0.0)
    p = sim.Arm().sensor_position('forearm', R_u, R_f)
    d = sim.Disturbance(0.0, 10.0, dipole_position=tuple(p + [0.0, 0.0, 0.1]), dipole_moment=(0.0, 0.0, 0.5))
    s = sim.simulate_session('static', duration=1.0, rate_hz=2.0, disturbance=d)
    world = np.einsum('nij,nj->ni', s.truth_si[2].R, s.truth_si[2].mag)
    np.testing.assert_allclose(world - B, np.tile([0.0, 0.0, 1e-7 * 2 * 0.5 / 0.1 ** 3], (2, 1)), atol=1e-12)


# ---------------------------------------------------------------- packets and frames

def test_frames_carry_the_default_packet():
    s = sim.simulate_session('free', duration=5.0, rate_hz=20.0, gyro=True, packet_start=65530)
    good, bad = oracle_deframe(b''.join(d for _, d in s.frames_bytes()))
    assert bad == 0 and len(good) == 2 * 100 == len(s.packets)
    seen = {1: [], 2: []}
    for k, packet in enumerate(good):
        am = am_fields(packet)
        nid = 1 + k % 2
        assert (am.source, am.type, am.length, am.group) == (nid, 0x81, 21, 0x22)
        assert len(am.data) == 21
        num, rssi, *vals = struct.unpack('>Hb3H3h3H', bytes(am.data))
        i = k // 2
        r = s.raw[nid]
        assert vals == [*r.accel[i], *r.mag[i], *r.gyro[i]]
        assert rssi == r.rssi[i]
        seen[nid].append(num)
    for nums in seen.values():
        assert nums[:8] == [65530, 65531, 65532, 65533, 65534, 65535, 0, 1]
    rssi = np.concatenate([r.rssi for r in s.raw.values()])
    assert -64 < rssi.mean() < -56 and rssi.dtype.kind == 'i'


def test_accel_mag_packet_is_15_bytes():
    s = sim.simulate_session('static', duration=1.0, rate_hz=4.0)
    t, nid, pkt = s.packets[0]
    assert (pkt.am_type, pkt.length, len(pkt.payload), pkt.src) == (0x80, 15, 15, 1)
    r = s.raw[1]
    expect = struct.pack('>Hb3H3h', 0, r.rssi[0], *r.accel[0], *r.mag[0])
    assert pkt.payload == expect
    frame = s.wire[0].data
    assert frame[:10] == bytes([0x7E, 0x45, 0x00, 0x00, 0x00, 0x00, 0x01, 0x0F, 0x22, 0x80])


def test_same_seed_same_bytes():
    a = b''.join(d for _, d in sim.simulate_session('free', duration=3.0, seed=7, gyro=True).frames_bytes())
    b = b''.join(d for _, d in sim.simulate_session('free', duration=3.0, seed=7, gyro=True).frames_bytes())
    c = b''.join(d for _, d in sim.simulate_session('free', duration=3.0, seed=8, gyro=True).frames_bytes())
    assert a == b and a != c and len(a) > 0


def test_many_sensors_with_their_own_ids():
    s = sim.simulate_session('flexion', duration=1.0, rate_hz=10.0, sensors=20)
    assert [x.node_id for x in s.sensors] == list(range(1, 21))
    assert [x.name for x in s.sensors[:4]] == ['upper_arm', 'forearm', 'upper_arm_3', 'forearm_4']
    good, bad = oracle_deframe(b''.join(d for _, d in s.frames_bytes()))
    assert bad == 0 and len(good) == 200
    assert sorted({am_fields(p).source for p in good}) == list(range(1, 21))
    left = sim.default_sensors(2, node_ids=(11, 12))
    assert [(x.node_id, x.segment) for x in left] == [(11, 'upper_arm'), (12, 'forearm')]


def test_both_arms_share_one_link_with_their_own_ids():
    right = sim.simulate_session('elevation', duration=2.0, rate_hz=10.0)
    left = sim.simulate_session('elevation', duration=2.0, rate_hz=10.0, side='left',
                                sensors=sim.default_sensors(2, node_ids=(3, 4), seed=1))
    assert left.joint_names[0] == 'left_shoulder_elevation'
    merged = list(sim.merge_wire(right, left))
    assert [t for t, _ in merged] == sorted(t for t, _ in merged)
    good, bad = oracle_deframe(b''.join(d for _, d in merged))
    assert bad == 0 and [am_fields(p).source for p in good[:8]] == [1, 2, 3, 4, 1, 2, 3, 4]
    assert len(good) == 80


def test_stream_continues_time_motion_and_packet_numbers():
    chunks = sim.stream_sessions('direction', duration=2.5, rate_hz=10.0, seed=1)
    a, b = next(chunks), next(chunks)
    whole = sim.simulate_session('direction', duration=5.0, rate_hz=10.0, seed=1)
    np.testing.assert_allclose(np.concatenate([a.t, b.t]), whole.t, atol=1e-12)
    np.testing.assert_allclose(np.concatenate([a.angles, b.angles]), whole.angles, atol=1e-12)
    assert list(b.raw[2].packet_number[:2]) == [25, 26]
    np.testing.assert_array_equal(a.sensors[0].misalignment, b.sensors[0].misalignment)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2 ** 16), garbage=st.floats(0, 0.3), bad_crc=st.floats(0, 0.3),
       drop=st.floats(0, 0.3))
def test_injected_fault_counts_are_exact(seed, garbage, bad_crc, drop):
    faults = sim.Faults(garbage_prob=garbage, bad_crc_prob=bad_crc, drop_prob=drop,
                        outages=((1.0, 1.5), (2.0, 2.5, 2)))
    s = sim.simulate_session('free', duration=3.0, rate_hz=20.0, seed=seed, faults=faults)
    fc = s.faults
    assert fc.outage == 2 * 10 + 10
    wire = b''.join(d for _, d in s.frames_bytes())
    good, bad = oracle_deframe(wire)
    assert len(good) == len(s.packets) - fc.dropped - fc.outage - fc.bad_crc
    assert bad == fc.bad_crc + fc.garbage_bursts
    assert sum(len(w.data) for w in s.wire if w.kind == 'garbage') == fc.garbage_bytes
    assert len(wire) == fc.garbage_bytes + sum(len(w.data) for w in s.wire if w.kind != 'garbage')
    # nothing from the silent windows reached the wire
    for p in good:
        am = am_fields(p)
        num = struct.unpack('>H', bytes(am.data[:2]))[0]
        t = num / 20.0
        assert not (1.0 <= t < 1.5) and not (am.source == 2 and 2.0 <= t < 2.5)


def test_weak_signal_window_lowers_rssi():
    s = sim.simulate_session('static', duration=4.0, rate_hz=10.0,
                             faults=sim.Faults(weak_signal=((2.0, 3.0, -90.0),)))
    r = s.raw[1].rssi
    inside = (s.t >= 2.0) & (s.t < 3.0)
    assert -94 < r[inside].mean() < -86 and -64 < r[~inside].mean() < -56


def test_layout_decoder_reads_the_simulated_packets():
    layout = pytest.importorskip('wimu_ros.core.layout')
    for gyro in (False, True):
        s = sim.simulate_session('free', duration=1.0, rate_hz=10.0, gyro=gyro)
        decoder = layout.PacketDecoder.from_config()
        for k, (_, nid, pkt) in enumerate(s.packets):
            (sample,) = decoder.decode(pkt)
            r, i = s.raw[nid], k // 2
            assert sample.node_id == nid and sample.packet_number == r.packet_number[i]
            assert sample.rssi == r.rssi[i] and sample.am_type == (0x81 if gyro else 0x80)
            np.testing.assert_array_equal(sample.accel, r.accel[i])
            np.testing.assert_array_equal(sample.mag, r.mag[i])
            if gyro:
                np.testing.assert_array_equal(sample.gyro, r.gyro[i])
            again = decoder.encode(nid, pkt.am_type, int(r.packet_number[i]), int(r.rssi[i]),
                                   r.accel[i], r.mag[i], None if r.gyro is None else r.gyro[i])
            assert again.payload == pkt.payload


def test_bad_arguments_name_the_culprit():
    with pytest.raises(ValueError, match="protocol 'wave'"):
        sim.simulate_session('wave')
    with pytest.raises(ValueError, match="speed 'medium'"):
        sim.protocol('free', speed='medium')
    with pytest.raises(ValueError, match='node_ids'):
        sim.default_sensors(2, node_ids=(1, 1))
    with pytest.raises(ValueError, match='rate_hz'):
        sim.protocol('free', rate_hz=0)
    with pytest.raises(ValueError, match=r'Faults.outages\[1\]'):
        sim.Faults(outages=((1.0, 2.0), (3.0,)))
    with pytest.raises(ValueError, match='Faults.drop_prob'):
        sim.Faults(drop_prob=1.5)


# ---------------------------------------------------------------- pty link

def _read_all(pty: PtySimulator, n_bytes: int, timeout: float = 10.0) -> bytes:
    """Open the slave with pyserial, then start the simulator and read n_bytes."""
    out = bytearray()
    with serial.Serial(pty.port, 115200, timeout=0.2) as ser:
        pty.start()
        deadline = time.monotonic() + timeout
        while len(out) < n_bytes and time.monotonic() < deadline:
            out += ser.read(4096)
        assert pty.wait(5.0)
    pty.stop()
    assert pty.error is None
    return bytes(out)


def test_pty_delivers_every_frame_in_order_to_pyserial():
    s = sim.simulate_session('free', duration=20.0, rate_hz=50.0, gyro=True, seed=5)
    expect = b''.join(d for _, d in s.frames_bytes())
    pty = PtySimulator(s, realtime=False)
    assert pty.port.startswith('/dev/pts/')
    got = _read_all(pty, len(expect))
    assert got == expect
    assert pty.frames_written == 2000 and pty.overflow_bytes == 0


def test_pty_realtime_pacing_and_callbacks():
    s = sim.simulate_session('static', duration=1.0, rate_hz=20.0)
    seen = []
    pty = PtySimulator(s.ticks(), realtime=True, speed=4.0, on_write=lambda item: seen.append(item[0]))
    expect = b''.join(d for _, d in s.frames_bytes())
    got = _read_all(pty, len(expect))
    assert got == expect
    assert seen == list(s.t) and pty.frames_written == 40 and pty.items_written == 20


def test_pty_drops_what_nobody_reads_and_counts_it():
    s = sim.simulate_session('free', duration=60.0, rate_hz=50.0, gyro=True)
    total = sum(len(d) for _, d in s.frames_bytes())
    pty = PtySimulator(s, realtime=False, write_timeout=0.0).start()
    assert pty.wait(10.0)
    pty.stop()
    assert pty.error is None and pty.overflow_bytes > 0
    assert pty.bytes_written + pty.overflow_bytes == total
    # nobody reads: each write that did not fit is listed with its item's time, what it took
    # and what it dropped (in order; all items before the first were written whole)
    items = list(s.frames_bytes())
    k = [t for t, _ in items].index(pty.overflows[0][0])
    assert sum(dropped for _, _, dropped, _ in pty.overflows) == pty.overflow_bytes
    assert pty.bytes_written >= sum(len(d) for _, d in items[:k]) + pty.overflows[0][1]
    lengths = {}
    for t, d in items[k:]:
        lengths.setdefault(t, set()).add(len(d))
    assert all(taken + dropped in lengths[t] and dropped > 0 for t, taken, dropped, _ in pty.overflows)
    assert [o[0] for o in pty.overflows] == sorted(o[0] for o in pty.overflows)
    assert len(pty.overflows) > 0.8 * (len(items) - k)  # the pty stays (nearly) full
    assert pty.max_behind == 0.0  # not paced
