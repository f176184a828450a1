import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from chunk_adapters.core.sim3 import Sim3, accumulate, is_rotation, umeyama


def random_sim3(rng) -> Sim3:
    return Sim3(float(np.exp(rng.normal(0, 0.7))), Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(),
                rng.normal(0, 10, 3))


def test_compose_inverse_roundtrip():
    rng = np.random.default_rng(1)
    for _ in range(50):
        A, B = random_sim3(rng), random_sim3(rng)
        x = rng.normal(size=(20, 3))
        assert np.allclose(A.compose(B).apply(x), A.apply(B.apply(x)), atol=1e-9)
        assert A.compose(A.inverse()).allclose(Sim3(), atol=1e-9)
        assert np.allclose(A.inverse().apply(A.apply(x)), x, atol=1e-8)
        M = A.matrix()
        assert Sim3.from_matrix(M).allclose(A, atol=1e-9)
        assert np.allclose((A @ B).matrix(), A.matrix() @ B.matrix(), atol=1e-8)


def test_apply_to_poses_is_rigid_and_moves_centres():
    rng = np.random.default_rng(2)
    S = random_sim3(rng)
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.random(5, random_state=3).as_matrix()
    T[:, :3, 3] = rng.normal(size=(5, 3))
    out = S.apply_to_poses(T)
    assert all(is_rotation(R) for R in out[:, :3, :3])
    assert np.allclose(out[:, :3, 3], S.apply(T[:, :3, 3]))
    assert np.allclose(out[:, :3, :3], S.R @ T[:, :3, :3])


def test_tuple_roundtrip_and_se3_flag():
    S = Sim3(1.0, np.eye(3), [1, 2, 3])
    assert S.is_se3()
    s, R, t = S.as_tuple()
    assert Sim3.from_tuple((np.array([s]), R, t)).allclose(S)
    assert not Sim3(1.01).is_se3()


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan, np.inf])
def test_invalid_scale_rejected(bad):
    with pytest.raises(ValueError, match="Sim3.s"):
        Sim3(bad)


def test_accumulate_products():
    rels = [Sim3(1.1), Sim3(0.5, t=[1, 0, 0]), Sim3(2.0)]
    acc = accumulate(rels)
    assert [round(a.s, 12) for a in acc] == [1.1, 0.55, 1.1]
    assert np.allclose(acc[1].t, [1.1, 0, 0])


def test_umeyama_recovers_known_transform():
    rng = np.random.default_rng(4)
    S = random_sim3(rng)
    src = rng.normal(size=(500, 3))
    T = umeyama(src, S.apply(src))
    assert T.allclose(S, atol=1e-9)
    T2 = umeyama(src, S.apply(src), with_scale=False)
    assert T2.s == 1.0


def test_umeyama_errors():
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="equal shape"):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="total weight"):
        umeyama(np.ones((5, 3)), np.ones((5, 3)), weights=np.zeros(5))
