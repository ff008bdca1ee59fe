"""Tests of firmware_py.kinematics (Stewart platform IK/FK, Jacobian, workspace)."""

import dataclasses
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py.kinematics import (
    ForwardKinematicsError,
    GeometryParams,
    StewartGeometry,
    WorkspaceError,
    check_workspace,
    forward_kinematics,
    in_workspace,
    inverse_kinematics,
    jacobian,
    leg_margins,
    lengths_and_jacobian,
    leg_second_order_term,
    leg_vectors,
    neutral_pose,
    planar_to_pose6,
    pose6_to_planar,
    pose_derivatives_from_legs,
    rotation_matrix,
)

GEOM = StewartGeometry.default()
H0 = GEOM.h0_m
DEG = math.pi / 180.0

det = settings(derandomize=True, deadline=None, max_examples=150)

angle = st.floats(-math.pi, math.pi, allow_nan=False)
# 6-DOF offsets from neutral well inside the default workspace (checked by in_workspace).
offset6 = st.tuples(*(st.floats(-0.04, 0.04) for _ in range(3)),
                    *(st.floats(-15 * DEG, 15 * DEG) for _ in range(3)))


def pose_from_offset(offset):
    return neutral_pose(GEOM) + np.asarray(offset, dtype=float)


def box_corners(yz_m=0.05, theta_deg=25.0):
    return np.array([planar_to_pose6(y, z, t * DEG, H0)
                     for y, z, t in itertools.product((-yz_m, yz_m), (-yz_m, yz_m),
                                                      (-theta_deg, theta_deg))])


def box_grid(yz_m=0.05, theta_deg=25.0, n=11):
    ys = np.linspace(-yz_m, yz_m, n)
    ts = np.linspace(-theta_deg, theta_deg, 2 * n - 1) * DEG
    y, z, t = np.meshgrid(ys, ys, ts, indexing="ij")
    return planar_to_pose6(y, z, t, H0).reshape(-1, 6)


# --- rotations and pose conventions ------------------------------------------------------------

@det
@given(angle, angle, angle)
def test_rotation_matrix_is_orthonormal(rx, ry, rz):
    R = rotation_matrix(rx, ry, rz)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)


def test_rotation_matrix_conventions():
    a = 0.3
    # Rx(a) rotates +y toward +z for positive a.
    np.testing.assert_allclose(rotation_matrix(a, 0, 0) @ [0, 1, 0], [0, math.cos(a), math.sin(a)])
    np.testing.assert_allclose(rotation_matrix(0, a, 0) @ [0, 0, 1], [math.sin(a), 0, math.cos(a)])
    np.testing.assert_allclose(rotation_matrix(0, 0, a) @ [1, 0, 0], [math.cos(a), math.sin(a), 0])
    rx, ry, rz = 0.2, -0.4, 1.1
    expected = rotation_matrix(0, 0, rz) @ rotation_matrix(0, ry, 0) @ rotation_matrix(rx, 0, 0)
    np.testing.assert_allclose(rotation_matrix(rx, ry, rz), expected, atol=1e-15)
    # Broadcast over leading axes.
    batch = rotation_matrix(np.array([rx, 0.0]), ry, rz)
    assert batch.shape == (2, 3, 3)
    np.testing.assert_allclose(batch[0], expected, atol=1e-15)


@det
@given(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(-1.0, 1.0))
def test_planar_mapping_round_trips(y2, z2, theta2):
    pose = planar_to_pose6(y2, z2, theta2, H0)
    np.testing.assert_allclose(pose, [0.0, y2, H0 + z2, theta2, 0.0, 0.0])
    np.testing.assert_allclose(pose6_to_planar(pose, H0), [y2, z2, theta2], atol=1e-15)


def test_planar_mapping_is_vectorised():
    q2 = np.random.default_rng(1).uniform(-0.05, 0.05, (4, 5, 3))
    pose = planar_to_pose6(q2[..., 0], q2[..., 1], q2[..., 2], H0)
    assert pose.shape == (4, 5, 6)
    np.testing.assert_allclose(pose6_to_planar(pose, H0), q2, atol=1e-15)
    np.testing.assert_allclose(pose6_to_planar(neutral_pose(GEOM), H0), [0, 0, 0])


# --- geometry --------------------------------------------------------------------------------

def test_default_geometry_layout():
    p = GeometryParams()
    assert GEOM.base_joints_m.shape == (6, 3) and GEOM.platform_joints_m.shape == (6, 3)
    np.testing.assert_allclose(np.linalg.norm(GEOM.base_joints_m[:, :2], axis=1), p.base_radius_m)
    np.testing.assert_allclose(np.linalg.norm(GEOM.platform_joints_m[:, :2], axis=1),
                               p.platform_radius_m)
    np.testing.assert_allclose(GEOM.base_joints_m[:, 2], 0.0)
    np.testing.assert_allclose(GEOM.platform_joints_m[:, 2], p.platform_joint_z_m)
    neutral = inverse_kinematics(GEOM, neutral_pose(GEOM))
    np.testing.assert_allclose(neutral, neutral[0])           # all legs equal at neutral
    assert p.leg_min_m < neutral[0] < p.leg_max_m
    stroke = p.leg_max_m - p.leg_min_m
    assert 0.15 <= stroke <= 0.25
    # Mirror symmetry about the y-z plane: x -> -x maps the joint set onto itself.
    for joints in (GEOM.base_joints_m, GEOM.platform_joints_m):
        mirrored = joints * [-1, 1, 1]
        d = np.linalg.norm(joints[:, None, :] - mirrored[None, :, :], axis=-1)
        assert np.all(d.min(axis=1) < 1e-12)
    # Classic layout: the two legs from one base pair go to different platform pairs, and
    # adjacent legs (1-2, 3-4, 5-6) meet at one platform pair.
    base_ang = np.arctan2(GEOM.base_joints_m[:, 1], GEOM.base_joints_m[:, 0])
    plat_ang = np.arctan2(GEOM.platform_joints_m[:, 1], GEOM.platform_joints_m[:, 0])

    def sep(a, b):
        return abs((a - b + math.pi) % (2 * math.pi) - math.pi)

    for i in range(6):
        j = (i + 1) % 6
        if i % 2 == 0:   # legs i, j meet at one platform pair, start from different base pairs
            assert sep(plat_ang[i], plat_ang[j]) == pytest.approx(2 * p.platform_half_angle_deg * DEG)
            assert sep(base_ang[i], base_ang[j]) > 60 * DEG
        else:            # legs i, j start from one base pair, go to different platform pairs
            assert sep(base_ang[i], base_ang[j]) == pytest.approx(2 * p.base_half_angle_deg * DEG)
            assert sep(plat_ang[i], plat_ang[j]) > 60 * DEG


def test_joint_arrays_are_read_only_and_geometry_frozen():
    with pytest.raises(ValueError):
        GEOM.base_joints_m[0, 0] = 1.0
    with pytest.raises(ValueError):
        GEOM.platform_joints_m[0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        GEOM.h0_m = 1.0
    # Arrays passed in are copied, so the caller's array cannot change the geometry.
    base = np.array(GEOM.base_joints_m)
    g = StewartGeometry(base, GEOM.platform_joints_m, H0, GEOM.leg_min_m, GEOM.leg_max_m)
    base[0, 0] = 5.0
    assert g.base_joints_m[0, 0] != 5.0


def test_from_params_equals_default():
    g = StewartGeometry.from_params(GeometryParams())
    np.testing.assert_array_equal(g.base_joints_m, GEOM.base_joints_m)
    np.testing.assert_array_equal(g.platform_joints_m, GEOM.platform_joints_m)
    assert (g.h0_m, g.leg_min_m, g.leg_max_m) == (GEOM.h0_m, GEOM.leg_min_m, GEOM.leg_max_m)


@pytest.mark.parametrize("field, value", [
    ("base_radius_m", -0.2),
    ("base_radius_m", 0.0),
    ("platform_radius_m", -0.1),
    ("base_half_angle_deg", 0.0),
    ("platform_half_angle_deg", 61.0),
    ("platform_joint_z_m", 0.01),
    ("h0_m", -0.1),
    ("h0_m", 0.9),            # neutral legs longer than leg_max_m
    ("h0_m", 0.2),            # neutral legs shorter than leg_min_m
    ("leg_min_m", 0.6),       # >= leg_max_m
    ("leg_min_m", -0.1),
    ("leg_max_m", float("nan")),
    ("base_radius_m", float("inf")),
    ("h0_m", "0.4"),
])
def test_bad_geometry_params_rejected(field, value):
    p = dataclasses.replace(GeometryParams(), **{field: value})
    with pytest.raises(ValueError, match=field):
        p.validate()
    with pytest.raises(ValueError, match=field):
        StewartGeometry.from_params(p)


def test_stewart_geometry_rejects_bad_arrays():
    with pytest.raises(ValueError, match="base_joints_m"):
        StewartGeometry(np.zeros((5, 3)), GEOM.platform_joints_m, H0, 0.2, 0.5)
    with pytest.raises(ValueError, match="leg_min_m"):
        StewartGeometry(GEOM.base_joints_m, GEOM.platform_joints_m, H0, 0.5, 0.2)


# --- workspace of the default geometry ----------------------------------------------------------

def test_default_geometry_reaches_box_corners_with_margin():
    corners = box_corners()
    assert corners.shape == (8, 6)
    assert np.all(in_workspace(GEOM, corners))
    assert leg_margins(GEOM, corners).min() > 0.02      # 2 cm to every limit
    for pose in corners:
        check_workspace(GEOM, pose)
    # The whole box (not only its corners), and a larger box as margin.
    assert leg_margins(GEOM, box_grid()).min() > 0.02
    assert np.all(in_workspace(GEOM, box_grid(0.06, 28.0)))
    lengths = inverse_kinematics(GEOM, box_grid())
    assert GEOM.leg_min_m < lengths.min() and lengths.max() < GEOM.leg_max_m


def test_default_geometry_is_well_conditioned_over_box():
    cond = np.linalg.cond(jacobian(GEOM, box_grid(n=5)))
    assert cond.max() < 100.0


# --- inverse kinematics ------------------------------------------------------------------------

def test_inverse_kinematics_is_vectorised():
    rng = np.random.default_rng(2)
    poses = neutral_pose(GEOM) + rng.uniform(-0.03, 0.03, (3, 4, 6))
    lengths = inverse_kinematics(GEOM, poses)
    assert lengths.shape == (3, 4, 6)
    assert leg_vectors(GEOM, poses).shape == (3, 4, 6, 3)
    for idx in np.ndindex(3, 4):
        np.testing.assert_allclose(lengths[idx], inverse_kinematics(GEOM, poses[idx]), rtol=1e-15)
    assert jacobian(GEOM, poses).shape == (3, 4, 6, 6)
    np.testing.assert_allclose(jacobian(GEOM, poses)[1, 2], jacobian(GEOM, poses[1, 2]), atol=1e-15)


def test_inverse_kinematics_of_a_pure_lift():
    dz = 0.03
    lifted = inverse_kinematics(GEOM, planar_to_pose6(0.0, dz, 0.0, H0))
    v0 = leg_vectors(GEOM, neutral_pose(GEOM))
    np.testing.assert_allclose(lifted, np.linalg.norm(v0 + [0, 0, dz], axis=-1))


def test_pose6_must_have_six_components():
    with pytest.raises(ValueError, match="pose6"):
        inverse_kinematics(GEOM, np.zeros(5))


# --- forward kinematics ------------------------------------------------------------------------

@det
@given(offset6)
def test_ik_fk_round_trip_6dof(offset):
    pose = pose_from_offset(offset)
    assert in_workspace(GEOM, pose)
    lengths = inverse_kinematics(GEOM, pose)
    found = forward_kinematics(GEOM, lengths)
    np.testing.assert_allclose(found[:3], pose[:3], atol=1e-9)
    np.testing.assert_allclose(found[3:], pose[3:], atol=1e-9)
    np.testing.assert_allclose(inverse_kinematics(GEOM, found), lengths, atol=1e-12)


@det
@given(offset6, st.tuples(*(st.floats(-1e-3, 1e-3) for _ in range(6))))
def test_fk_from_previous_pose_needs_few_iterations(offset, step):
    """The HIL use: the previous pose (one step away) as initial guess converges quickly."""
    pose = pose_from_offset(offset)
    previous = pose - np.asarray(step)
    found = forward_kinematics(GEOM, inverse_kinematics(GEOM, pose), initial_pose=previous,
                               max_iter=4)
    np.testing.assert_allclose(found, pose, atol=1e-9)


def test_fk_round_trip_at_box_corners():
    for pose in box_corners():
        found = forward_kinematics(GEOM, inverse_kinematics(GEOM, pose))
        np.testing.assert_allclose(found, pose, atol=1e-9)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_fk_rejects_non_finite_lengths(bad):
    lengths = inverse_kinematics(GEOM, neutral_pose(GEOM))
    lengths[2] = bad
    with pytest.raises(ForwardKinematicsError, match="finite"):
        forward_kinematics(GEOM, lengths)


def test_fk_rejects_lengths_outside_limits():
    lengths = inverse_kinematics(GEOM, neutral_pose(GEOM))
    lengths[4] = GEOM.leg_max_m + 0.01
    with pytest.raises(ForwardKinematicsError, match="leg 5.*outside limits"):
        forward_kinematics(GEOM, lengths)
    lengths[4] = GEOM.leg_min_m - 0.01
    with pytest.raises(ForwardKinematicsError, match="leg 5"):
        forward_kinematics(GEOM, lengths)
    # Within the tolerance is accepted (e.g. a drive that overshoots by a hair).
    lengths = np.full(6, GEOM.leg_max_m + 1e-4)
    forward_kinematics(GEOM, lengths)
    with pytest.raises(ForwardKinematicsError, match="shape"):
        forward_kinematics(GEOM, np.ones(5) * 0.4)
    assert issubclass(ForwardKinematicsError, ValueError)


@pytest.mark.parametrize("lengths", [
    [0.28, 0.51] * 3,
    [0.51, 0.28] * 3,
    [0.27, 0.27, 0.27, 0.52, 0.52, 0.52],
])
def test_fk_rejects_unreachable_lengths_within_limits(lengths):
    with pytest.raises(ForwardKinematicsError, match="unreachable"):
        forward_kinematics(GEOM, lengths)


def test_fk_rejects_singular_jacobian():
    # All platform joints in one point: the rotation columns of J vanish (rank 3).
    plat = np.zeros((6, 3))
    g = StewartGeometry(GEOM.base_joints_m, plat, H0, GEOM.leg_min_m, GEOM.leg_max_m)
    lengths = inverse_kinematics(g, neutral_pose(g) + [0.01, 0, 0, 0, 0, 0])
    with pytest.raises(ForwardKinematicsError, match="singular"):
        forward_kinematics(g, lengths)
    with pytest.raises(ForwardKinematicsError, match="singular"):
        pose_derivatives_from_legs(g, neutral_pose(g), np.zeros(6), np.zeros(6))


# --- Jacobian and second-order term ------------------------------------------------------------

def fd_jacobian(pose, eps=1e-6):
    cols = []
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        cols.append((inverse_kinematics(GEOM, pose + d) - inverse_kinematics(GEOM, pose - d))
                    / (2 * eps))
    return np.column_stack(cols)


@det
@given(offset6)
def test_jacobian_matches_central_differences(offset):
    pose = pose_from_offset(offset)
    np.testing.assert_allclose(jacobian(GEOM, pose), fd_jacobian(pose), atol=1e-8)


@det
@given(offset6)
def test_lengths_and_jacobian_are_inverse_kinematics_and_jacobian(offset):
    """One pose (the single-pose fast path) and a batch (the array path)."""
    pose = pose_from_offset(offset)
    lengths, jac = lengths_and_jacobian(GEOM, pose)
    np.testing.assert_allclose(lengths, inverse_kinematics(GEOM, pose), rtol=0, atol=1e-14)
    np.testing.assert_allclose(jac, fd_jacobian(pose), atol=1e-8)
    batch = np.stack((pose, neutral_pose(GEOM)))
    lengths_b, jac_b = lengths_and_jacobian(GEOM, batch)
    np.testing.assert_allclose(lengths_b, inverse_kinematics(GEOM, batch), rtol=0, atol=1e-14)
    np.testing.assert_allclose(jac_b, jacobian(GEOM, batch), rtol=0, atol=1e-14)


def trajectory(t):
    """A smooth 6-DOF test trajectory: pose, rates, accs at times t (N,) -> (N, 6) each."""
    t = np.asarray(t, dtype=float)[..., None]
    amp = np.array([0.02, 0.03, 0.025, 0.3, 0.2, 0.15])
    w = np.array([3.0, 5.0, 4.0, 6.0, 2.5, 7.0])
    phase = np.array([0.1, 0.7, 1.3, 0.4, 2.0, 2.6])
    pose = neutral_pose(GEOM) + amp * np.sin(w * t + phase)
    rates = amp * w * np.cos(w * t + phase)
    accs = -amp * w ** 2 * np.sin(w * t + phase)
    return pose, rates, accs


def test_second_order_term_matches_finite_differences_of_trajectory():
    dt = 1e-4
    t = np.linspace(0.0, 2.0, 41)
    pose, rates, accs = trajectory(t)
    legs_minus = inverse_kinematics(GEOM, trajectory(t - dt)[0])
    legs_0 = inverse_kinematics(GEOM, pose)
    legs_plus = inverse_kinematics(GEOM, trajectory(t + dt)[0])
    leg_accs_fd = (legs_plus - 2 * legs_0 + legs_minus) / dt ** 2
    leg_rates_fd = (legs_plus - legs_minus) / (2 * dt)
    jac = jacobian(GEOM, pose)
    h = leg_second_order_term(GEOM, pose, rates)
    assert h.shape == (41, 6)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", jac, rates), leg_rates_fd, atol=1e-7)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", jac, accs) + h, leg_accs_fd, atol=1e-5)
    # h is quadratic in the rates, is not negligible here, and vanishes at rest.
    assert np.abs(h).max() > 1e-2
    np.testing.assert_allclose(leg_second_order_term(GEOM, pose[3], 2 * rates[3]),
                               4 * h[3], rtol=1e-12)
    np.testing.assert_allclose(leg_second_order_term(GEOM, pose[3], np.zeros(6)), 0.0)


@det
@given(offset6, st.tuples(*(st.floats(-1.0, 1.0) for _ in range(6))))
def test_second_order_term_is_rates_hessian_rates(offset, rates):
    pose = pose_from_offset(offset)
    qd = np.asarray(rates)
    eps = 1e-4
    # Second directional derivative of the leg lengths along qd.
    fd = (inverse_kinematics(GEOM, pose + eps * qd) - 2 * inverse_kinematics(GEOM, pose)
          + inverse_kinematics(GEOM, pose - eps * qd)) / eps ** 2
    np.testing.assert_allclose(leg_second_order_term(GEOM, pose, qd), fd, atol=1e-5)


def test_pose_derivatives_from_legs_recovers_trajectory():
    dt = 1e-4
    for t in np.linspace(0.0, 2.0, 9):
        pose, rates, accs = (a[0] for a in trajectory([t]))
        before, after = inverse_kinematics(GEOM, trajectory([t - dt, t + dt])[0])
        now = inverse_kinematics(GEOM, pose)
        leg_rates = (after - before) / (2 * dt)
        leg_accs = (after - 2 * now + before) / dt ** 2
        qd, qdd = pose_derivatives_from_legs(GEOM, pose, leg_rates, leg_accs)
        np.testing.assert_allclose(qd, rates, atol=1e-6)
        np.testing.assert_allclose(qdd, accs, atol=1e-4)
        # Exact leg data (from J and h) are inverted exactly.
        jac = jacobian(GEOM, pose)
        exact = pose_derivatives_from_legs(GEOM, pose, jac @ rates,
                                           jac @ accs + leg_second_order_term(GEOM, pose, rates))
        np.testing.assert_allclose(exact[0], rates, atol=1e-12)
        np.testing.assert_allclose(exact[1], accs, atol=1e-10)


def test_pose_derivatives_from_legs_is_vectorised():
    pose, rates, accs = trajectory(np.linspace(0, 1, 5))
    jac = jacobian(GEOM, pose)
    leg_rates = np.einsum("nij,nj->ni", jac, rates)
    leg_accs = np.einsum("nij,nj->ni", jac, accs) + leg_second_order_term(GEOM, pose, rates)
    qd, qdd = pose_derivatives_from_legs(GEOM, pose, leg_rates, leg_accs)
    np.testing.assert_allclose(qd, rates, atol=1e-12)
    np.testing.assert_allclose(qdd, accs, atol=1e-10)


# --- workspace checks --------------------------------------------------------------------------

def test_check_workspace_rejects_outside_poses():
    high = planar_to_pose6(0.0, 0.25, 0.0, H0)            # legs far too long
    with pytest.raises(WorkspaceError, match=r"leg \d length .* violates leg_max_m"):
        check_workspace(GEOM, high)
    low = planar_to_pose6(0.0, -0.2, 0.0, H0)             # legs far too short
    with pytest.raises(WorkspaceError, match="violates leg_min_m"):
        check_workspace(GEOM, low)
    # Leg lengths alone allow large pure tilts (no joint-angle limits are modelled), so take a
    # corner of a larger box: y2 = z2 = 8 cm, theta2 = -40 deg.
    tilted = planar_to_pose6(0.08, 0.08, -40 * DEG, H0)
    with pytest.raises(WorkspaceError, match="leg"):
        check_workspace(GEOM, tilted)
    for pose in (high, low, tilted):
        assert not in_workspace(GEOM, pose)
        assert leg_margins(GEOM, pose).min() < 0
    with pytest.raises(WorkspaceError, match="not finite"):
        check_workspace(GEOM, [0, 0, np.nan, 0, 0, 0])
    assert not in_workspace(GEOM, [0, 0, np.nan, 0, 0, 0])
    assert issubclass(WorkspaceError, ValueError)


def test_check_workspace_names_the_leg_and_sample():
    pose = neutral_pose(GEOM)
    lengths = inverse_kinematics(GEOM, pose)
    # Translate along one base-to-platform leg direction: that leg lengthens the most.
    u0 = leg_vectors(GEOM, pose)[0] / lengths[0]
    far = pose.copy()
    far[:3] += u0 * 0.2
    worst = int(np.argmax(inverse_kinematics(GEOM, far) - GEOM.leg_max_m))
    with pytest.raises(WorkspaceError, match=f"leg {worst + 1} "):
        check_workspace(GEOM, far)
    batch = np.stack([pose, pose, far])
    with pytest.raises(WorkspaceError, match=r"at sample \(2,\)"):
        check_workspace(GEOM, batch)
    np.testing.assert_array_equal(in_workspace(GEOM, batch), [True, True, False])


def test_check_workspace_leg_rates():
    pose = neutral_pose(GEOM)
    check_workspace(GEOM, pose, leg_rates=np.full(6, 0.1), leg_rate_max=0.2)
    rates = np.array([0.0, 0.0, -0.3, 0.0, 0.0, 0.0])
    with pytest.raises(WorkspaceError, match="leg 3 rate .* leg_rate_max"):
        check_workspace(GEOM, pose, leg_rates=rates, leg_rate_max=0.2)
    with pytest.raises(WorkspaceError, match="leg 3 rate"):
        check_workspace(GEOM, pose, leg_rates=[0, 0, np.nan, 0, 0, 0], leg_rate_max=0.2)
    check_workspace(GEOM, pose, leg_rates=rates)           # no limit given: not checked


def test_leg_margins():
    margins = leg_margins(GEOM, neutral_pose(GEOM))
    neutral = inverse_kinematics(GEOM, neutral_pose(GEOM))
    expected = min(neutral[0] - GEOM.leg_min_m, GEOM.leg_max_m - neutral[0])
    np.testing.assert_allclose(margins, expected)
    assert leg_margins(GEOM, box_grid(n=3)).shape == (3 * 3 * 5, 6)


# --- the one-pose scalar form (the HIL plant's) against the array forms --------------------------

@settings(derandomize=True, deadline=None, max_examples=200)
@given(offset6, st.tuples(*(st.floats(-2e-3, 2e-3) for _ in range(6))),
       st.tuples(*(st.floats(-0.5, 0.5) for _ in range(6))),
       st.tuples(*(st.floats(-8.0, 8.0) for _ in range(6))))
def test_pose_kinematics_equals_fk_and_pose_derivatives(offset, guess_offset, leg_rates, leg_accs):
    """PoseKinematics.solve gives forward_kinematics_with_ik + pose_derivatives_from_legs to a
    few ulps (the same Newton steps, the maths in another order)."""
    from firmware_py.kinematics import PoseKinematics, forward_kinematics_with_ik

    truth = pose_from_offset(offset)
    legs = inverse_kinematics(GEOM, truth)
    guess = truth + np.asarray(guess_offset)
    pose, ik = forward_kinematics_with_ik(GEOM, legs, guess, tol_m=1e-10)
    qd, qdd = pose_derivatives_from_legs(GEOM, pose, leg_rates, leg_accs, _ik=ik)
    got = PoseKinematics(GEOM).solve(legs, leg_rates, leg_accs, guess, tol_m=1e-10)
    np.testing.assert_allclose(got[0], pose, rtol=0, atol=1e-14)
    np.testing.assert_allclose(got[1], qd, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(got[2], qdd, rtol=1e-11, atol=1e-11)


def test_pose_kinematics_hands_the_hard_cases_to_the_array_forms():
    """Out-of-limit, non-finite and unreachable lengths raise what forward_kinematics raises;
    a start far from the pose still converges; a near-singular geometry raises 'singular'."""
    from firmware_py.kinematics import PoseKinematics

    pk = PoseKinematics(GEOM)
    z = np.zeros(6)
    legs = inverse_kinematics(GEOM, neutral_pose(GEOM))
    with pytest.raises(ForwardKinematicsError, match="outside limits"):
        pk.solve(np.r_[legs[:5], GEOM.leg_max_m + 0.01], z, z, neutral_pose(GEOM))
    with pytest.raises(ForwardKinematicsError, match="finite"):
        pk.solve(np.r_[legs[:5], np.nan], z, z, neutral_pose(GEOM))
    with pytest.raises(ForwardKinematicsError, match="unreachable|converge|diverged|singular"):
        pk.solve([GEOM.leg_min_m] * 3 + [GEOM.leg_max_m] * 3, z, z, neutral_pose(GEOM))
    truth = pose_from_offset((0.03, -0.02, 0.01, 0.1, -0.05, 0.08))
    pose, qd, qdd = pk.solve(inverse_kinematics(GEOM, truth), z, z, neutral_pose(GEOM))
    np.testing.assert_allclose(pose, truth, atol=1e-9)
    assert qd == pytest.approx([0.0] * 6, abs=1e-15)
    plat = np.zeros((6, 3))
    g = StewartGeometry(GEOM.base_joints_m, plat, H0, GEOM.leg_min_m, GEOM.leg_max_m)
    with pytest.raises(ForwardKinematicsError, match="singular"):
        PoseKinematics(g).solve(inverse_kinematics(g, neutral_pose(g) + [0.01, 0, 0, 0, 0, 0]),
                                z, z, neutral_pose(g))


# --- all rows at once (the HIL plant's record) --------------------------------------------------

@settings(derandomize=True, deadline=None, max_examples=30)
@given(st.lists(offset6, min_size=1, max_size=12))
def test_fk_batch_equals_fk_row_by_row(offsets):
    """forward_kinematics_batch gives every row's pose (exact to rounding: one Newton step more
    than the tolerance needs) and the _ik_jac tuple at it."""
    from firmware_py.kinematics import _ik_jac, forward_kinematics_batch

    truth = np.array([pose_from_offset(o) for o in offsets])
    legs = inverse_kinematics(GEOM, truth)
    poses, ik = forward_kinematics_batch(GEOM, legs, tol_m=1e-10)
    np.testing.assert_allclose(poses, truth, rtol=0, atol=1e-13)
    for row, lengths in zip(poses, legs):
        np.testing.assert_allclose(row, forward_kinematics(GEOM, lengths, tol_m=1e-14), rtol=0,
                                   atol=1e-13)
    for got, fresh in zip(ik, _ik_jac(GEOM, poses)):
        assert np.array_equal(got, fresh)


def test_fk_batch_hands_bad_rows_to_the_single_form():
    """A row outside the limits within limit_tol_m is solved alone; a non-finite or unreachable
    row raises the single form's error; a batch that starts at the truth stays there."""
    from firmware_py.kinematics import forward_kinematics_batch

    good = inverse_kinematics(GEOM, pose_from_offset((0.01, 0.02, -0.01, 0.1, 0.0, -0.05)))
    poses, _ = forward_kinematics_batch(GEOM, np.array([good, good]))
    assert np.allclose(inverse_kinematics(GEOM, poses), good, atol=1e-12)
    with pytest.raises(ForwardKinematicsError, match="finite"):
        forward_kinematics_batch(GEOM, np.array([good, np.r_[good[:5], np.nan]]))
    with pytest.raises(ForwardKinematicsError, match="outside limits"):
        forward_kinematics_batch(GEOM, np.array([good, np.r_[good[:5], GEOM.leg_max_m + 0.01]]))
    with pytest.raises(ForwardKinematicsError, match="unreachable|converge|diverged|singular"):
        forward_kinematics_batch(GEOM, np.array([good, [GEOM.leg_min_m] * 3
                                                 + [GEOM.leg_max_m] * 3]))
    # a pure lift whose legs end 0.5 mm beyond leg_max_m (within limit_tol_m): solved alone
    lo, hi = 0.0, 0.3
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        legs = inverse_kinematics(GEOM, neutral_pose(GEOM) + [0, 0, mid, 0, 0, 0])
        lo, hi = (mid, hi) if legs.max() < GEOM.leg_max_m + 5e-4 else (lo, mid)
    edge = inverse_kinematics(GEOM, neutral_pose(GEOM) + [0, 0, lo, 0, 0, 0])
    assert edge.max() > GEOM.leg_max_m
    poses, _ = forward_kinematics_batch(GEOM, np.array([good, edge]))
    np.testing.assert_allclose(poses[1], forward_kinematics(GEOM, edge), atol=1e-9)
    np.testing.assert_allclose(poses[1][2], H0 + lo, atol=1e-9)
    with pytest.raises(ForwardKinematicsError, match="shape"):
        forward_kinematics_batch(GEOM, good)
