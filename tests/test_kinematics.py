"""Forward kinematics and point Jacobians (pure logic, no bus)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yourdfpy

from cellguard.core.geometry import InvalidInput, UnknownName
from cellguard.core.kinematics import Chain
from cellguard.core.robot_model import default_urdf_path

REPO = Path(__file__).resolve().parent.parent
REFERENCE = REPO.parent / "shared" / "reference" / "abb_irb120_support"
REFERENCE_URDF = REFERENCE / "irb120_3_58.urdf"
needs_reference = pytest.mark.skipif(
    not REFERENCE_URDF.is_file(), reason=f"reference IRB-120 support package not found at {REFERENCE}"
)

OURS = default_urdf_path()


def urdfs():
    out = [pytest.param(OURS, id="cellguard")]
    out.append(pytest.param(REFERENCE_URDF, id="reference", marks=needs_reference))
    return out


@pytest.mark.parametrize("path", urdfs())
def test_zero_pose_flange(path):
    chain = Chain.from_urdf(path)
    flange = chain.link_pose(np.zeros(6), "flange")
    np.testing.assert_allclose(flange[:3, 3], [0.374, 0.0, 0.630], atol=1e-12)
    np.testing.assert_allclose(flange[:3, :3], np.eye(3), atol=1e-12)
    tool0 = chain.link_pose(np.zeros(6), "tool0")
    # tool0: z axis along base +x (pointing out of the flange)
    np.testing.assert_allclose(tool0[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("path", urdfs())
def test_joint_origins_at_zero(path):
    chain = Chain.from_urdf(path)
    poses = chain.link_poses(np.zeros(6))
    expect = {
        "link_1": [0, 0, 0],
        "link_2": [0, 0, 0.290],
        "link_3": [0, 0, 0.560],
        "link_4": [0, 0, 0.630],
        "link_5": [0.302, 0, 0.630],
        "link_6": [0.374, 0, 0.630],
    }
    for name, xyz in expect.items():
        np.testing.assert_allclose(poses[chain.link_index(name)][:3, 3], xyz, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("path", urdfs())
def test_fk_matches_yourdfpy(path):
    chain = Chain.from_urdf(path)
    urdf = yourdfpy.URDF.load(str(path), load_meshes=False, load_collision_meshes=False)
    assert tuple(urdf.actuated_joint_names) == chain.joint_names
    rng = np.random.default_rng(1234)
    worst = 0.0
    for _ in range(200):
        q = rng.uniform(chain.lower_rad, chain.upper_rad)
        urdf.update_cfg(q)
        poses = chain.link_poses(q)
        for i, name in enumerate(chain.link_names):
            ref = urdf.get_transform(name, chain.link_names[0])
            worst = max(worst, float(np.abs(ref - poses[i]).max()))
    assert worst < 1e-9


def test_our_urdf_matches_reference_kinematics_and_limits():
    if not REFERENCE_URDF.is_file():
        pytest.skip(f"reference not found at {REFERENCE}")
    ours = Chain.from_urdf(OURS)
    ref = Chain.from_urdf(REFERENCE_URDF)
    assert ours.joint_names == ref.joint_names == tuple(f"joint_{i}" for i in range(1, 7))
    assert set(ours.link_names) == set(ref.link_names)
    np.testing.assert_array_equal(ours.lower_rad, ref.lower_rad)
    np.testing.assert_array_equal(ours.upper_rad, ref.upper_rad)
    np.testing.assert_array_equal(ours.velocity_limit_rad_s, ref.velocity_limit_rad_s)
    rng = np.random.default_rng(7)
    for _ in range(50):
        q = rng.uniform(ours.lower_rad, ours.upper_rad)
        for name in ours.link_names:
            np.testing.assert_allclose(ours.link_pose(q, name), ref.link_pose(q, name), atol=1e-12)


def test_limits_and_names():
    chain = Chain.from_urdf(OURS)
    assert chain.link_names[0] == "base_link"
    for name in ["base_link", "link_1", "link_2", "link_3", "link_4", "link_5", "link_6", "flange", "tool0"]:
        assert name in chain.link_names
    np.testing.assert_allclose(chain.upper_rad, [2.87979, 1.91986, 1.22173, 2.79253, 2.094395, 6.98132])
    np.testing.assert_allclose(chain.lower_rad, [-2.87979, -1.91986, -1.91986, -2.79253, -2.094395, -6.98132])
    np.testing.assert_allclose(chain.velocity_limit_rad_s, [4.36332, 4.36332, 4.36332, 5.58505, 5.58505, 7.33038])
    for arr in (chain.lower_rad, chain.upper_rad, chain.velocity_limit_rad_s, chain.parent_from_joint):
        with pytest.raises(ValueError):
            arr[0] = 0.0
    # topological order: every parent precedes its child
    for i, p in enumerate(chain.parent_index):
        assert p < i


def test_unknown_link_lists_valid_names():
    chain = Chain.from_urdf(OURS)
    with pytest.raises(UnknownName) as err:
        chain.link_pose(np.zeros(6), "link_7")
    assert "link_7" in str(err.value) and "link_6" in str(err.value) and "flange" in str(err.value)


def test_wrong_joint_count():
    chain = Chain.from_urdf(OURS)
    with pytest.raises(InvalidInput) as err:
        chain.link_poses(np.zeros(5))
    assert err.value.field == "q_rad"


@pytest.mark.parametrize("link", ["link_2", "link_4", "link_6", "tool0"])
def test_jacobian_matches_finite_differences(link):
    chain = Chain.from_urdf(OURS)
    rng = np.random.default_rng(42)
    for _ in range(20):
        q = rng.uniform(chain.lower_rad, chain.upper_rad)
        offset_in_link = rng.uniform(-0.2, 0.2, size=3)
        pose = chain.link_pose(q, link)
        p = pose[:3, :3] @ offset_in_link + pose[:3, 3]
        jac = chain.jacobian_point(q, link, p)
        assert jac.shape == (3, 6)
        h = 1e-6
        num = np.zeros((3, 6))
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            tp = chain.link_pose(q + dq, link)
            tm = chain.link_pose(q - dq, link)
            num[:, j] = ((tp[:3, :3] @ offset_in_link + tp[:3, 3]) - (tm[:3, :3] @ offset_in_link + tm[:3, 3])) / (2 * h)
        np.testing.assert_allclose(jac, num, atol=1e-8)


def test_jacobian_zero_columns_for_joints_after_link():
    chain = Chain.from_urdf(OURS)
    q = np.array([0.3, -0.2, 0.4, 1.0, -0.5, 2.0])
    jac = chain.jacobian_point(q, "link_2", chain.link_pose(q, "link_2")[:3, 3] + [0.0, 0.0, 0.1])
    np.testing.assert_array_equal(jac[:, 2:], 0.0)
    assert np.abs(jac[:, :2]).max() > 0


def test_prismatic_and_fixed_joints(tmp_path):
    urdf = tmp_path / "slider.urdf"
    urdf.write_text(
        """<robot name="slider">
  <link name="world"/><link name="carriage"/><link name="arm"/><link name="tip"/>
  <joint name="slide" type="prismatic"><parent link="world"/><child link="carriage"/>
    <origin xyz="0 0 0.5" rpy="0 0 0.3"/><axis xyz="0.6 0.8 0"/><limit lower="-1" upper="1" velocity="1" effort="0"/></joint>
  <joint name="turn" type="continuous"><parent link="carriage"/><child link="arm"/>
    <origin xyz="0.1 0 0" rpy="0.2 0 0"/><axis xyz="0 0.6 0.8"/></joint>
  <joint name="fix" type="fixed"><parent link="arm"/><child link="tip"/><origin xyz="0.3 0 0" rpy="0 0.1 0"/></joint>
</robot>"""
    )
    chain = Chain.from_urdf(urdf)
    assert chain.joint_names == ("slide", "turn")
    assert np.isinf(chain.upper_rad[1])
    ref = yourdfpy.URDF.load(str(urdf), load_meshes=False)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = np.array([rng.uniform(-1, 1), rng.uniform(-7, 7)])
        ref.update_cfg(q)
        poses = chain.link_poses(q)
        for i, name in enumerate(chain.link_names):
            np.testing.assert_allclose(poses[i], ref.get_transform(name, "world"), atol=1e-12)
        p = poses[chain.link_index("tip")][:3, 3]
        jac = chain.jacobian_point(q, "tip", p)
        h = 1e-6
        for j in range(2):
            dq = np.zeros(2)
            dq[j] = h
            num = (chain.link_pose(q + dq, "tip")[:3, 3] - chain.link_pose(q - dq, "tip")[:3, 3]) / (2 * h)
            np.testing.assert_allclose(jac[:, j], num, atol=1e-8)
