"""Network building blocks: growing a trained policy wider keeps what it computes."""
import pytest

torch = pytest.importorskip("torch")

from training.networks import PointPolicy, ValueNet, grow_state_dict  # noqa: E402


def _trained_like(net):
    torch.manual_seed(1)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.3)  # weights far from the initialisation, as after training
    return net


def test_grown_actor_and_critic_compute_the_same_and_have_room_to_learn():
    small = _trained_like(PointPolicy((16, 32), (64, 64), -2.3))
    big = PointPolicy((16, 32), (128, 96), -2.3)
    sd, grown = grow_state_dict(small.state_dict(), big)
    big.load_state_dict(sd)
    assert any(g.startswith("head.2.weight (64, 64) -> (96, 128)") for g in grown)
    pts, pro = torch.randn(9, 32, 3), torch.randn(9, 12)
    torch.testing.assert_close(big(pts, pro), small(pts, pro), rtol=0, atol=1e-6)
    # the new units are alive: their outputs' weights get a gradient
    big(pts, pro).pow(2).sum().backward()
    assert big.head[4].weight.grad[:, 64:].abs().sum() > 0

    c_small = _trained_like(ValueNet(20, 5, (32, 32)))
    c_big = ValueNet(20, 5, (64, 32))
    c_big.load_state_dict(grow_state_dict(c_small.state_dict(), c_big)[0])
    s, g = torch.randn(4, 20), torch.tensor([0, 1, 2, 4])
    torch.testing.assert_close(c_big(s, g), c_small(s, g), rtol=0, atol=1e-6)


def test_growing_refuses_to_shrink_or_change_structure():
    small, big = PointPolicy((16, 32), (64, 64)), PointPolicy((16, 32), (128, 128))
    with pytest.raises(ValueError, match="cannot grow"):
        grow_state_dict(big.state_dict(), small)
    with pytest.raises(ValueError, match="structure"):
        grow_state_dict(small.state_dict(), PointPolicy((16, 32), (64, 64, 64)))


def test_growing_refuses_a_changed_input():
    # the critic's first layer takes the state and a geometry one-hot: more geometries is not a wider layer
    with pytest.raises(ValueError, match="input changes"):
        grow_state_dict(ValueNet(20, 5, (32, 32)).state_dict(), ValueNet(20, 6, (32, 32)))


def test_a_feature_constant_in_training_is_ignored():
    """Body-x/y specific force is exactly 0 in the drag-free simulator: its variance is 0 and a
    0.2 m/s^2 sensor error used to become +/-10 standard deviations (the policy then failed
    every episode). It now reads 0; the other features are standardised as before."""
    from training.networks import RunningNorm

    norm = RunningNorm(3)
    x = torch.randn(1000, 3)
    x[:, 1] = 0.0
    norm.update(x)
    noisy = x[:5].clone()
    noisy[:, 1] = 0.2
    out = norm(noisy)
    assert torch.all(out[:, 1] == 0.0)
    want = (x[:5, [0, 2]] - norm.mean[[0, 2]]) / norm.var[[0, 2]].sqrt()
    torch.testing.assert_close(out[:, [0, 2]], want, rtol=1e-4, atol=1e-4)


def test_point_encoder_max_before_its_last_activation_is_the_activation_before_the_max():
    # the encoder applies ELU after the max over points (cheaper); that is only right for an increasing
    # activation, and must give what the per-point activation followed by the max gives
    enc = _trained_like(PointPolicy()).encoder
    pts = torch.randn(256, 32, 3) * 2.0
    with torch.no_grad():
        reference = torch.cat([enc.act(enc.net(pts)).amax(dim=1), enc.summaries(pts)], dim=-1)
        assert torch.equal(enc(pts, pts), reference)
