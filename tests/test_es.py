"""Evolution strategies on the deterministic policy: the perturbed head, the fitness, a short run."""
import numpy as np
import pytest
import torch

from sim_bridge.env import EnvConfig, GapVecEnv
from training.es import ESArgs, PerturbedHead, fly_groups, train
from training.networks import PointPolicy
from training.ppo import TorchEvalPolicy, load_point_actor


def _actor(seed=0):
    torch.manual_seed(seed)
    a = PointPolicy((16, 32), (32, 32))
    with torch.no_grad():  # a head that is not ~0, so that perturbations show
        for m in a.head:
            if isinstance(m, torch.nn.Linear):
                m.weight.normal_(0, 0.3)
    return a.eval()


def _obs(n, seed=1):
    env = GapVecEnv(n, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=seed)
    return obs


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_unperturbed_groups_fly_the_actor_itself(layers):
    actor = _actor()
    head = PerturbedHead(actor, layers)
    obs = _obs(12)
    ref = TorchEvalPolicy(actor)(obs, None)
    flat = head.flat()[None].repeat(3, 1)
    got = head.actions(np.repeat(obs["gap_points"][None], 3, 0).reshape(-1, 32, 3),
                       np.repeat(obs["proprio"][None], 3, 0).reshape(-1, 12), flat)
    np.testing.assert_allclose(got, np.tile(ref, (3, 1)), atol=1e-6)


def test_a_perturbation_changes_only_its_own_group_and_load_round_trips():
    actor = _actor()
    head = PerturbedHead(actor, 1)
    assert head.n == 32 * 4 + 4
    obs = _obs(6)
    theta = head.flat()
    flat = torch.stack([theta, theta + 0.05 * torch.randn(head.n)])
    pts = np.concatenate([obs["gap_points"]] * 2)
    pro = np.concatenate([obs["proprio"]] * 2)
    a = head.actions(pts, pro, flat)
    np.testing.assert_allclose(a[:6], TorchEvalPolicy(actor)(obs, None), atol=1e-6)
    assert np.abs(a[6:] - a[:6]).max() > 1e-3
    head.load(flat[1])
    np.testing.assert_allclose(TorchEvalPolicy(actor)(obs, None), a[6:], atol=1e-6)
    with pytest.raises(ValueError):
        PerturbedHead(actor, 4)


def test_fitness_is_the_same_for_the_same_weights_on_the_same_tasks():
    actor = _actor()
    head = PerturbedHead(actor, 1)
    env = GapVecEnv(2 * 5, "hard", config=EnvConfig(max_episode_steps=40, informed_reset_prob=0.0), autoreset=False)
    tasks = env.tasks.sample(np.random.default_rng(0), 5)
    fit, ok = fly_groups(head, env, tasks, head.flat()[None].repeat(2, 1), 40, 0.25)
    assert fit.shape == ok.shape == (2, 5)
    np.testing.assert_array_equal(ok[0], ok[1])
    # common random numbers: the same weights on the same tasks fly the same (to float32 rounding
    # of the batched product)
    np.testing.assert_allclose(fit[0], fit[1], atol=1e-6)


def test_margin_fitness_keeps_the_passes_and_grades_every_episode(plain_teacher):
    """Through a ghost wall the passes are exactly the real wall's (the flights are the same up to
    the first contact); the margin term ranks every pass above every failure and grades both."""
    from gaprt.policy import OnnxPolicy
    from training.perturb_search import fly

    actor = load_point_actor(plain_teacher)[0].eval()
    head = PerturbedHead(actor, 1)
    M = 48
    real = GapVecEnv(M, "hard", config=EnvConfig(max_episode_steps=120, informed_reset_prob=0.0), autoreset=False)
    tasks = real.tasks.sample(np.random.default_rng(4), M)
    obs, _ = real.reset(options={"tasks": tasks})
    policy = OnnxPolicy(plain_teacher, threads=1)
    _, ok_real, _, _ = fly(real, obs, lambda o, t: policy(o)[0], 120)
    ghost = GapVecEnv(2 * M, "hard", config=EnvConfig(max_episode_steps=120, informed_reset_prob=0.0,
                                                      ghost_wall=True), autoreset=False)
    fit, ok = fly_groups(head, ghost, tasks, head.flat()[None].repeat(2, 1), 120, 0.25, w_margin=0.5)
    np.testing.assert_array_equal(ok[0], ok_real)
    assert 5 <= ok_real.sum() <= M - 5, "the batch should hold passes and failures"
    assert np.all((fit[0] > 1.0) == ok[0])
    assert np.all(fit[0][~ok[0]] >= -0.5) and np.all(fit[0][ok[0]] > 1.0)
    assert len(np.unique(np.round(fit[0][~ok[0]], 6))) > 3, "failures are graded, not all equal"
    with pytest.raises(ValueError, match="ghost_wall"):
        fly_groups(head, real, tasks, head.flat()[None], 120, 0.25, w_margin=0.5)


def test_a_short_run_moves_only_the_searched_weights_and_checkpoints(tmp_path):
    args = ESArgs(source="models/point_hard.onnx", out=str(tmp_path / "es"), pairs=2, tasks=4, iterations=2,
                  eval_every=2, eval_episodes=10, horizon=80, lr=1e-3)
    res = train(args, log=lambda *_: None)
    assert [h["iteration"] for h in res["history"]] == [0, 2]
    assert all(0.0 <= h["success_rate"] <= 1.0 for h in res["history"])
    before = load_point_actor(args.source)[0].state_dict()
    after = torch.load(tmp_path / "es" / "es_00002.pt", weights_only=False)["actor"]
    changed = sorted(k for k in before if not torch.equal(before[k], after[k]))
    assert changed == ["head.4.bias", "head.4.weight"]
    # the ONNX snapshot flies the checkpoint's actor and says where it came from
    from training.onnx_import import point_actor_from_onnx

    onnx_actor, training = point_actor_from_onnx(tmp_path / "es" / "es_00002.onnx")
    assert training["fine_tune"]["updates"] == 2 and training["fine_tune"]["source"] == args.source
    assert all(torch.allclose(onnx_actor.state_dict()[k], after[k], atol=1e-6) for k in ("head.4.weight", "head.4.bias"))
    # resuming to 3 updates continues from update 2 (the same as one run to 3), also from a
    # checkpoint written before the margin settings existed
    ck = torch.load(tmp_path / "es" / "es_00002.pt", weights_only=False)
    for k in ("w_margin", "margin_scale_m"):
        del ck["args"][k]
    torch.save(ck, tmp_path / "es" / "es_00002.pt")
    res3 = train(ESArgs(**{**args.__dict__, "iterations": 3}), log=lambda *_: None)
    assert [h["iteration"] for h in res3["history"]] == [0, 2, 3]
    one = ESArgs(**{**args.__dict__, "out": str(tmp_path / "one"), "iterations": 3, "eval_every": 3})
    train(one, log=lambda *_: None)
    a = torch.load(tmp_path / "es" / "es_00003.pt", weights_only=False)["theta"]
    b = torch.load(tmp_path / "one" / "es_00003.pt", weights_only=False)["theta"]
    torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="other settings"):
        train(ESArgs(**{**args.__dict__, "sigma": 0.1}), log=lambda *_: None)
