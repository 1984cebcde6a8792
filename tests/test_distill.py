"""Distillation: the chunk buffer, the collector's stored GRU states and episode flags,
behaviour cloning on a tiny problem, a tiny run that checkpoints and resumes, the unified
(two-teacher) student, the export of a run and the CLI."""
import argparse
import csv
import hashlib
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """Every test here runs with one torch thread (conftest.one_torch_thread)."""


from gaprt.contract import CAMERA, HOVER_ACTION, IMAGE_SHAPE  # noqa: E402
from sim_bridge.env import SUCCESS  # noqa: E402
from training.distill import (  # noqa: E402
    ChunkBuffer,
    Collector,
    DistillArgs,
    add_parser,
    args_from_namespace,
    buffer_loss,
    distill,
    init_student,
    make_groups,
    make_student,
    run,
    train_on_buffer,
)
from training.export import export_point_policy  # noqa: E402
from training.networks import PointPolicy  # noqa: E402

SMALL = dict(hidden=16, channels=(8, 16, 16, 16), feature_dim=32, head=(32,), torch_threads=1)


def _tiny(teacher: str, out, **extra) -> dict:
    """DistillArgs fields of a run that takes seconds: 2 envs, 16-sample iterations, the SMALL network."""
    return dict(teacher=teacher, num_envs=2, chunk_len=8, bc_steps=16, bc_epochs=1, steps_per_iter=16, capacity=64,
                epochs=1, batch=2, max_episode_steps=12, out=str(out), **SMALL, **extra)


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    """A random point policy whose actions vary with the observation (not just hover)."""
    torch.manual_seed(0)
    actor = PointPolicy(init_action=torch.tensor(HOVER_ACTION, dtype=torch.float32))
    for p in actor.head.parameters():
        p.data.normal_(0, 0.3)
    path = tmp_path_factory.mktemp("teacher") / "teacher.onnx"
    return str(export_point_policy(actor, path, training={"algorithm": "random test teacher",
                                                          "awareness_reward": True}))


def _chunks(rng, n, L, marker0=0):
    img = np.concatenate([rng.uniform(0, CAMERA.max_depth_m, (n, L, 1, *IMAGE_SHAPE[1:])),
                          (rng.random((n, L, 1, *IMAGE_SHAPE[1:])) < 0.5)], axis=2).astype(np.float32)
    pro = np.repeat(np.arange(marker0, marker0 + n, dtype=np.float32)[:, None, None], L, 1).repeat(12, 2)
    lab = rng.uniform(-1, 1, (n, L, 4)).astype(np.float32)
    return img, pro, lab, np.zeros((n, L), bool)


def test_buffer_round_trip_is_compact_and_exact_to_a_millimetre():
    rng = np.random.default_rng(0)
    buf = ChunkBuffer(capacity_samples=8, chunk_len=4, hidden=3)
    img, pro, lab, st = _chunks(rng, 2, 4)
    st[1, 2] = True
    slots = buf.add(img, pro, lab, st, h0=np.ones((2, 3), np.float32))
    b = buf.get(slots)
    assert b["image"].shape == (2, 4, *IMAGE_SHAPE) and b["h0"].shape == (1, 2, 3)
    np.testing.assert_allclose(b["image"][:, :, 0].numpy(), img[:, :, 0], atol=0.5e-3 + 1e-6)
    np.testing.assert_array_equal(b["image"][:, :, 1].numpy(), img[:, :, 1])
    np.testing.assert_array_equal(b["label"].numpy(), lab)
    assert b["start"][1, 2] and int(b["start"].sum()) == 1 and bool(b["valid"].all())
    assert buf.depth.dtype == np.uint16 and buf.mask.dtype == np.uint8
    assert 48 * 1024 <= ChunkBuffer.bytes_per_sample() < 49 * 1024


def test_buffer_drops_the_oldest_chunks_at_capacity():
    rng = np.random.default_rng(1)
    buf = ChunkBuffer(capacity_samples=3 * 2, chunk_len=2, hidden=4)
    assert buf.capacity == 3
    for i in range(5):  # chunks marked 0..4, one at a time
        buf.add(*_chunks(rng, 1, 2, marker0=i))
    held = sorted(int(buf.proprio[c, 0, 0]) for c in buf.held())
    assert held == [2, 3, 4] and buf.size == 3 and buf.samples == 6 and buf.added == 5
    buf.add(*_chunks(rng, 2, 2, marker0=10))  # two at once: 2 and 3 go
    assert sorted(int(buf.proprio[c, 0, 0]) for c in buf.held()) == [4, 10, 11]
    with pytest.raises(ValueError, match="raise the capacity"):
        buf.reserve(4)


def test_a_kept_buffer_reopens_as_it_was_and_refuses_other_files(tmp_path):
    buf = ChunkBuffer(capacity_samples=3 * 2, chunk_len=2, hidden=4, path=tmp_path / "buf")
    twin = ChunkBuffer(capacity_samples=3 * 2, chunk_len=2, hidden=4)  # in RAM, fed the same chunks
    for b in (buf, twin):
        rng = np.random.default_rng(2)
        for i in range(4):  # one more than it holds: the ring has wrapped
            b.add(*_chunks(rng, 1, 2, marker0=i), h0=np.full((1, 4), i, np.float32))
    buf.flush()
    state = buf.state_dict()
    del buf
    again = ChunkBuffer.reopen(tmp_path / "buf", state, hidden=4)
    assert (again.ptr, again.size, again.added, again.samples) == (twin.ptr, twin.size, twin.added, twin.samples)
    for name in ChunkBuffer.ARRAYS:
        np.testing.assert_array_equal(getattr(again, name), getattr(twin, name))
    rng = np.random.default_rng(3)
    assert sorted(int(again.proprio[c, 0, 0]) for c in again.held()) == [1, 2, 3]
    again.add(*_chunks(rng, 1, 2, marker0=9))  # it goes on where it stopped: the oldest (1) is dropped
    assert sorted(int(again.proprio[c, 0, 0]) for c in again.held()) == [2, 3, 9]
    with pytest.raises(ValueError, match="checkpoint's buffer"):
        ChunkBuffer.reopen(tmp_path / "buf", state, hidden=5)  # h0 of another width
    (tmp_path / "buf" / "label.npy").unlink()
    with pytest.raises(FileNotFoundError, match="label.npy"):
        ChunkBuffer.reopen(tmp_path / "buf", state, hidden=4)


def test_a_kept_buffer_refuses_a_disk_without_room_for_it(tmp_path, monkeypatch):
    import shutil

    import training.distill as d

    monkeypatch.setattr(d.shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10**12, 10**12 - 10**6, 10**6))
    with pytest.raises(OSError, match="needs .* GiB of disk.*--buffer-in-ram"):
        ChunkBuffer(capacity_samples=64, chunk_len=4, hidden=8, path=tmp_path / "buf")
    ChunkBuffer(capacity_samples=64, chunk_len=4, hidden=8)  # in RAM: no disk needed


def test_beta_schedule():
    a = DistillArgs(beta0=0.5, beta_decay=0.5, beta_min=0.1)
    assert a.beta(0) == 1.0 and a.beta(1) == 0.5 and a.beta(2) == 0.25 and a.beta(5) == 0.1
    assert a.iterations == 1 + a.dagger_iterations
    assert DistillArgs(num_envs=4, chunk_len=8).steps_per_env(33) == 16  # rounded up to whole chunks


def test_collector_stores_the_students_state_and_episode_starts(teacher):
    """Chunks tile each env's stream; each chunk's stored h0 is the state the student had there:
    running the previous chunk from its own h0 (with its resets) lands on it."""
    torch.manual_seed(0)
    args = DistillArgs(teacher=teacher, num_envs=2, chunk_len=4, max_episode_steps=6, **SMALL)
    groups = make_groups(args)
    student = make_student(args)
    for p in student.head.parameters():
        p.data.normal_(0, 0.3)
    buf = ChunkBuffer(64, 4, args.hidden)
    col = Collector(groups, args.hidden, np.random.default_rng(0))
    col.reset(0, beta=0.0)  # the student drives
    st = col.collect(student, buf, 16, beta=0.0)
    assert st["samples"] == 32 and len(st["outcome"]) >= 4 and st["student"].all()  # 6-step episodes
    slots = st["slots"].reshape(-1, 2)  # [chunk k, env n]
    starts = buf.start[slots]  # [k, n, L]
    assert starts[0, :, 0].all()  # the first step is an episode start
    assert starts.sum() >= 4 + 2  # episodes of <= 6 steps start inside the chunks too
    assert np.all(buf.h0[slots[0]] == 0)
    with torch.no_grad():
        for k in range(len(slots) - 1):
            b = buf.get(slots[k])
            _, hT = student.sequence(b["image"], b["proprio"], b["h0"], b["start"])
            nxt = buf.h0[slots[k + 1]]
            for n in range(2):
                if starts[k + 1, n, 0]:
                    assert np.all(nxt[n] == 0)
                else:
                    np.testing.assert_allclose(hT[0, n].numpy(), nxt[n], atol=1e-3)
    assert st["frames"] >= 32 and st["render_s"] > 0


def test_near_gap_labels_weigh_more(teacher):
    """label_weight: 1 far out, 1 + W at the wall and past it; the collector stores it per sample."""
    args = DistillArgs(teacher=teacher, num_envs=2, chunk_len=4, max_episode_steps=6, near_gap_weight=3.0,
                       near_gap_scale_m=0.5, **SMALL)
    np.testing.assert_allclose(args.label_weight(np.array([-50.0, -0.5, 0.0, 0.2])),
                               [1.0, 1.0 + 3.0 * np.exp(-1.0), 4.0, 4.0], rtol=1e-6)
    assert np.all(DistillArgs().label_weight(np.array([-0.1, -3.0])) == 1.0)
    groups = make_groups(args)
    buf = ChunkBuffer(64, 4, args.hidden)
    col = Collector(groups, args.hidden, np.random.default_rng(0), label_weight=args.label_weight)
    col.reset(0, beta=1.0)
    xg0 = np.concatenate([g.env.xg for g in groups])
    st = col.collect(make_student(args), buf, 4, beta=1.0)
    first = buf.weight[st["slots"].reshape(-1, 2)[0], 0]  # step 0 of each env's first chunk
    np.testing.assert_allclose(first, args.label_weight(xg0), rtol=1e-6)
    assert np.all(buf.get(st["slots"])["weight"].numpy() >= 1.0)


def _per_env(buf: ChunkBuffer, slots: np.ndarray, name: str, n: int) -> np.ndarray:
    """``buf.<name>`` of a collection's ``slots`` as [env, step] (chunks tile each env's stream)."""
    a = getattr(buf, name)[slots.reshape(-1, n)]  # [chunk k, env, L, ...]
    return np.swapaxes(a, 0, 1).reshape(n, -1, *a.shape[3:])


class _ScriptedTeacher:
    """A teacher whose plans 'pass' where ``passes(env)`` [N] says (what a CEM teacher's passing_plans and
    plan_passes report), labelling with ``inner``; it records what the collector asks it to forget."""

    def __init__(self, inner, env, passes=None):
        self.inner, self.env, self.passes, self.forgot = inner, env, passes, []

    def __call__(self, obs):
        return self.inner(obs)

    def passing_plans(self):
        return self.passes(self.env)

    def plan_passes(self):
        return self.passes(self.env)

    def forget(self, mask):
        self.forgot.append(np.flatnonzero(mask))


def test_failed_student_flights_weigh_more(teacher):
    """fail_weight: every sample of a student-driven episode that fails (6-step episodes: all time out
    or crash) weighs W; the episode still in flight when the collection ends, and teacher-driven
    failures, weigh 1."""
    args = DistillArgs(teacher=teacher, num_envs=2, chunk_len=4, max_episode_steps=6, **SMALL)
    groups = make_groups(args)
    for beta, w_failed in ((0.0, 3.0), (1.0, 1.0)):
        buf = ChunkBuffer(64, 4, args.hidden)
        col = Collector(groups, args.hidden, np.random.default_rng(0), fail_weight=3.0)
        col.reset(0, beta=beta)
        st = col.collect(make_student(args), buf, 16, beta=beta)
        assert len(st["outcome"]) >= 4 and not (st["outcome"] == SUCCESS).any()
        w, start = _per_env(buf, st["slots"], "weight", 2), _per_env(buf, st["slots"], "start", 2)
        for n in range(2):
            cuts = list(np.flatnonzero(start[n])) + [16]
            assert len(cuts) >= 3  # at least one episode ended inside the collection
            for a, b in zip(cuts[:-2], cuts[1:-1]):  # whole episodes: failed
                assert np.all(w[n, a:b] == w_failed), (beta, n, a, b, w[n])
            assert np.all(w[n, cuts[-2]:] == 1.0)  # the one in flight


def test_the_students_own_informed_reset_flies_failed_flights_again():
    """self_reset: failed student flights leave their snapshots in the pool; the next collection
    puts envs back into them at chunk boundaries, with the GRU state of then as the chunk's h0 (not
    an episode start), observing what the flight saw there; a restored flight that fails again is
    pooled again only while it has uses left; a planning teacher forgets the restored envs' plans;
    the drivers' draws are those of a run without. Two gap sets (groups) of two envs each.
    The shipped student flies (it reaches 1.4-1.5 m out, where the snapshots are taken, after 20-37
    steps) and its 45-step episodes time out."""
    from training.onnx_import import pixel_student_from_onnx

    student, _ = pixel_student_from_onnx("models/pixel.onnx")
    args = DistillArgs(teacher="models/point_hard.onnx", teacher2="models/point_hard.onnx", gaps2="simple",
                       num_envs=4, chunk_len=4, max_episode_steps=45)
    groups = make_groups(args)

    for g in groups:
        g.teacher = _ScriptedTeacher(g.teacher, g.env)
    buf = ChunkBuffer(1024, 4, student.hidden)
    col = Collector(groups, student.hidden, np.random.default_rng(0), self_reset_prob=1.0,
                    self_reset_m=(1.4, 1.5), self_reset_uses=1)
    col.reset(0, beta=0.0)
    st0 = col.collect(student, buf, 64, beta=0.0)
    assert st0["restores"] == 0 and not st0["restored"].any()  # nothing from an earlier collection yet
    assert not (st0["outcome"] == SUCCESS).any() and st0["pool"] == len(st0["outcome"]) >= 2
    entries = [e for pool in col.pool.entries for e in pool]
    assert all(e.state["steps"] >= 10 and np.any(e.h) for e in entries)  # mid-flight, the GRU warm
    xg = -np.array([e.state["xg"] for e in entries])
    assert np.all((xg >= 1.35) & (xg <= 1.5))  # taken once the flight came within its distance
    assert all(len(p) >= 1 for p in col.pool.entries)  # both gap sets
    pro0, dep0 = _per_env(buf, st0["slots"], "proprio", 4), _per_env(buf, st0["slots"], "depth", 4)
    seen = {(n // 2, pro0[n, t].tobytes(), dep0[n, t].tobytes()) for n in range(4) for t in range(64)}
    st1 = col.collect(student, buf, 64, beta=0.0)
    assert st1["restores"] == len(entries)
    slots1 = st1["slots"].reshape(-1, 4)
    h0, start, proprio, depth = buf.h0[slots1], buf.start[slots1], buf.proprio[slots1], buf.depth[slots1]
    restored = [(k, n) for k in range(len(slots1)) for n in range(4)
                if any(np.array_equal(h0[k, n], e.h) for e in entries)]
    assert len(restored) == len(entries)
    for k, n in restored:
        assert not start[k, n, 0]  # the GRU goes on from the pooled state
        # what the failed flight observed there, image too, on its own gap set
        assert (n // 2, proprio[k, n, 0].tobytes(), depth[k, n, 0].tobytes()) in seen
    forgot = sorted(2 * i + int(x) for i, g in enumerate(groups) for m in g.teacher.forgot for x in m)
    assert forgot == sorted(n for _, n in restored)
    assert st1["restored"].sum() == len(entries) and not (st1["outcome"][st1["restored"]] == SUCCESS).any()
    assert all(e.uses == 0 for pool in col.pool.entries for e in pool)  # uses 1: the restored ones are not back

    # the same draws of drivers with and without the pool
    runs = []
    for prob in (0.0, 1.0):
        col = Collector(make_groups(args), student.hidden, np.random.default_rng(5), self_reset_prob=prob)
        col.reset(0, beta=0.5)
        runs.append(col.collect(student, ChunkBuffer(1024, 4, student.hidden), 64, beta=0.5))
    np.testing.assert_array_equal(runs[0]["student"], runs[1]["student"])
    np.testing.assert_array_equal(runs[0]["outcome"], runs[1]["outcome"])


def test_the_own_informed_reset_from_the_last_pass_pools_the_point_of_loss(teacher):
    """self_reset_from="last-pass": a failed flight's pooled state is the last one at which the teacher's
    plan passed (here a scripted teacher whose plans 'pass' at steps 3 and 7 of env 0's episodes
    only): the newer replaces the older, and a flight without one leaves nothing."""
    args = DistillArgs(teacher=teacher, num_envs=2, chunk_len=4, max_episode_steps=10, **SMALL)
    groups = make_groups(args)
    g = groups[0]
    g.teacher = _ScriptedTeacher(g.teacher, g.env, lambda env: np.isin(env.steps, [3, 7]) & (np.arange(env.num_envs) == 0))
    col = Collector(groups, args.hidden, np.random.default_rng(0), self_reset_prob=1.0, self_reset_from="last-pass")
    col.reset(0, beta=0.0)
    st = col.collect(make_student(args), ChunkBuffer(256, 4, args.hidden), 24, beta=0.0)
    assert len(st["outcome"]) >= 4 and not (st["outcome"] == SUCCESS).any()  # 10-step episodes time out
    entries = col.pool.entries[0]
    assert entries and all(int(e.state["steps"]) == 7 for e in entries)
    assert len(entries) == 2  # env 0's two 10-step episodes; env 1's plans never passed
    with pytest.raises(ValueError, match="CEM teacher"):
        Collector(make_groups(args), args.hidden, np.random.default_rng(0), self_reset_prob=1.0,
                  self_reset_from="last-pass")


def test_labels_of_plans_that_do_not_pass_weigh_less(teacher):
    """hopeless_weight: a sample whose teacher's plan in force does not pass (here scripted: env 1
    at odd steps) has its weight (the near-gap weight too) multiplied by W; the others keep theirs.
    Refused without a teacher whose plans score passes."""
    args = DistillArgs(teacher=teacher, num_envs=2, chunk_len=4, max_episode_steps=6, near_gap_weight=3.0, **SMALL)
    groups = make_groups(args)
    g = groups[0]
    g.teacher = _ScriptedTeacher(g.teacher, g.env, lambda env: ~((np.arange(env.num_envs) == 1) & (env.steps % 2 == 1)))
    buf = ChunkBuffer(64, 4, args.hidden)
    col = Collector(groups, args.hidden, np.random.default_rng(0), label_weight=args.label_weight, hopeless_weight=0.25)
    col.reset(0, beta=0.0)
    steps, xg = [], []
    orig = g.env.step

    def step(a):  # record each env's episode step and wall distance as the sample is written
        steps.append(g.env.steps.copy())
        xg.append(g.env.xg.copy())
        return orig(a)

    g.env.step = step
    st = col.collect(make_student(args), buf, 16, beta=0.0)
    w = _per_env(buf, st["slots"], "weight", 2)  # [env, t]
    steps, xg = np.stack(steps).T, np.stack(xg).T
    want = args.label_weight(xg.ravel()).reshape(2, -1) * np.where((np.arange(2)[:, None] == 1) & (steps % 2 == 1), 0.25, 1.0)
    np.testing.assert_allclose(w, want, rtol=1e-6)
    assert (w[1] < args.label_weight(xg[1])).sum() >= 6
    with pytest.raises(ValueError, match="CEM teacher"):
        Collector(make_groups(args), args.hidden, np.random.default_rng(0), hopeless_weight=0.5)


def test_a_run_resumed_with_other_logged_options_keeps_its_files_columns(teacher, tmp_path):
    """progress.csv: the self-reset's columns exist only with --self-reset; a run resumed with it on
    (or off) writes rows under the header its file already has, not wider or narrower ones."""
    out = tmp_path / "run"
    kw = _tiny(teacher, out)
    distill(DistillArgs(dagger_iterations=1, **kw), log=lambda m: None)
    distill(DistillArgs(dagger_iterations=2, self_reset_prob=0.5, **kw), log=lambda m: None)
    with open(out / "progress.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert len(rows) == 4 and "restores" not in rows[0]
    assert {len(r) for r in rows} == {len(rows[0])}


def test_a_cem_teacher_forgets_the_plans_of_restored_envs(teacher):
    g = make_groups(DistillArgs(teacher=teacher, num_envs=3, teacher_cem=8, cem_knots=1, cem_knot_steps=20))[0]
    obs, _ = g.env.reset(seed=0)
    g.teacher(obs)
    assert g.teacher.search.planned.all()
    g.teacher.forget(np.array([True, False, True]))
    np.testing.assert_array_equal(g.teacher.search.planned, [False, True, False])


def test_a_cem_teacher_plans_on_the_true_state_of_a_noisy_env(teacher, tmp_path, capsys):
    """With sensor noise and latency on the student, the CEM teacher's copies fly the true state and it
    reads the clean observation: its labels are those it gives on a noise-free env in the same state."""
    kw = dict(teacher=teacher, num_envs=3, teacher_cem=8, cem_knots=1, cem_knot_steps=20)
    clean = make_groups(DistillArgs(**kw))[0]
    noisy = make_groups(DistillArgs(**kw, noise={"accel_m_s2": 0.5, "latency_steps": [2, 2]}))[0]
    oc, _ = clean.env.reset(seed=4)
    on, _ = noisy.env.reset(seed=4)
    for _ in range(3):  # a few steps, so that the late readings differ from the present
        a = np.tile(HOVER_ACTION, (3, 1))
        a[:, 2] = 0.3
        oc = clean.env.step(a)[0]
        on = noisy.env.step(a)[0]
    assert not np.array_equal(on["proprio"], on["proprio_clean"])
    np.testing.assert_array_equal(on["proprio_clean"], oc["proprio"])
    want = clean.teacher(oc)[0]
    got = noisy.teacher({"gap_points": on["gap_points_clean"], "proprio": on["proprio_clean"]})[0]
    np.testing.assert_array_equal(got, want)
    assert noisy.teacher.search.planned.all()
    _, ns = _cli(["distill", "--teacher", teacher, "--out", str(tmp_path / "n"), "--teacher-cem", "8",
                  "--noise", "latency_steps=0,2", "--teacher-sees-noise"])
    assert run(ns) == 2 and "--teacher-sees-noise" in capsys.readouterr().err
    assert not (tmp_path / "n").exists()


def test_buffer_loss_is_the_label_weighted_mean():
    """Two chunks, the second weighing 3x: buffer_loss is the weighted mean of their losses."""
    from training.student import chunk_loss

    torch.manual_seed(0)
    student = make_student(DistillArgs(**SMALL))
    rng = np.random.default_rng(3)
    buf = ChunkBuffer(8, 4, 16)
    slots = buf.add(*_chunks(rng, 2, 4))
    buf.weight[slots[1]] = 3.0
    with torch.no_grad():
        per = [chunk_loss(student, **{k: v for k, v in zip(("image", "proprio", "label", "starts", "valid", "h0"),
                                                           (b["image"], b["proprio"], b["label"], b["start"],
                                                            b["valid"], b["h0"]))}).item()
               for b in (buf.get(slots[:1]), buf.get(slots[1:]))]
    assert per[0] != pytest.approx(per[1])  # otherwise any weighting would pass
    assert buffer_loss(student, buf) == pytest.approx((per[0] + 3.0 * per[1]) / 4.0, rel=1e-5)


def test_noisy_student_clean_teacher(teacher):
    """With sensor noise the student's proprioception is noisy; the teacher labels from the
    clean readings (a privileged teacher)."""
    args = DistillArgs(teacher=teacher, num_envs=2, chunk_len=4, noise={"accel_m_s2": 0.5, "attitude_rad": 0.05},
                       **SMALL)
    groups = make_groups(args)
    seen = []
    real = groups[0].teacher

    class Spy:
        def __call__(self, obs):
            seen.append({k: v.copy() for k, v in obs.items()})
            return real(obs)

        def __getattr__(self, name):
            return getattr(real, name)

    groups[0].teacher = Spy()
    col = Collector(groups, args.hidden, np.random.default_rng(0))
    col.reset(0, beta=1.0)
    buf = ChunkBuffer(64, 4, args.hidden)
    obs_before = col.obs[0]
    col.collect(make_student(args), buf, 4, beta=1.0)
    first = seen[0]
    np.testing.assert_array_equal(first["proprio"], obs_before["proprio_clean"])
    assert np.abs(obs_before["proprio"] - obs_before["proprio_clean"])[:, 5:8].max() > 0.05  # the student's is noisy
    np.testing.assert_array_equal(buf.get(np.array([0]))["proprio"][0, 0].numpy(), obs_before["proprio"][0])
    # a teacher trained with the noise reads what the student reads
    seen.clear()
    col = Collector(groups, args.hidden, np.random.default_rng(0), teacher_sees_noise=True)
    col.reset(0, beta=1.0)
    obs_before = col.obs[0]
    col.collect(make_student(args), ChunkBuffer(64, 4, args.hidden), 4, beta=1.0)
    np.testing.assert_array_equal(seen[0]["proprio"], obs_before["proprio"])
    assert not np.array_equal(seen[0]["proprio"], obs_before["proprio_clean"])


def test_behaviour_cloning_reduces_the_label_loss(teacher):
    torch.manual_seed(0)
    args = DistillArgs(teacher=teacher, num_envs=4, chunk_len=16, max_episode_steps=60, **SMALL)
    student = make_student(args)
    buf = ChunkBuffer(512, 16, args.hidden)
    col = Collector(make_groups(args), args.hidden, np.random.default_rng(0))
    col.reset(1, beta=1.0)
    st = col.collect(student, buf, 64, beta=1.0)  # 256 teacher-driven samples
    assert not st["student"].any()
    student.update_norms(torch.from_numpy(buf.proprio[st["slots"]]))
    before = buffer_loss(student, buf)
    opt = torch.optim.Adam(student.parameters(), lr=3e-3)
    tr = train_on_buffer(student, opt, buf, epochs=6, batch=4, rng=np.random.default_rng(0))
    after = buffer_loss(student, buf)
    assert tr["samples"] == 6 * 256 and tr["samples_per_s"] > 0
    print(f"BC label loss {before:.4f} -> {after:.4f}")
    assert after < 0.5 * before, (before, after)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_a_run_whose_buffer_was_not_kept_refills_it_on_resume(teacher, tmp_path):
    out = tmp_path / "run"
    kw = _tiny(teacher, out)
    distill(DistillArgs(dagger_iterations=0, keep_buffer=False, **kw), log=lambda m: None)
    assert not (out / "buffer").exists() and "buffer" not in torch.load(out / "checkpoint.pt", weights_only=False)
    logs = []  # resumed with the default (keep it): there is nothing to reopen, so one refill pass, then kept
    res = distill(DistillArgs(dagger_iterations=1, **kw), log=logs.append)
    assert any("not reopened: the checkpoint names no kept buffer" in m for m in logs)
    assert any("refilled the buffer with 16 samples" in m for m in logs)
    assert res["env_steps"] == 16 + 16 + 16  # BC, the refill pass, iteration 2
    assert torch.load(out / "checkpoint.pt", weights_only=False)["buffer"]["size"] == 4
    logs.clear()  # a kept buffer of another capacity is not reopened either: refilled into a new one
    distill(DistillArgs(dagger_iterations=2, **{**kw, "capacity": 128}), log=logs.append)
    assert any("not reopened: it holds 8 chunks of 8 steps" in m and "16 of 8" in m for m in logs)
    assert any("refilled the buffer with 16 samples" in m for m in logs)
    assert torch.load(out / "checkpoint.pt", weights_only=False)["buffer"]["capacity"] == 16


def test_tiny_distill_run_checkpoints_resumes_and_exports(teacher, tmp_path):
    from gaprt.policy import OnnxPolicy
    from training.export import export_run, is_distill_run

    out = tmp_path / "run"
    kw = _tiny(teacher, out)
    logs = []
    res = distill(DistillArgs(dagger_iterations=1, **kw), log=logs.append)
    assert (out / "checkpoint.pt").exists() and (out / "args.json").exists()
    rows = _rows(out / "progress.csv")
    assert [r["phase"] for r in rows] == ["bc", "dagger"] and res["env_steps"] == 32
    assert float(rows[0]["beta"]) == 1.0 and float(rows[1]["beta"]) == 0.5
    assert float(rows[0]["render_fps"]) > 0 and float(rows[0]["train_samples_per_s"]) > 0
    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ck["iteration"] == 2 and "opt" in ck and "proprio_norm.mean" in ck["student"]
    assert float(ck["student"]["proprio_norm.count"]) > 30  # norm statistics travel with the student

    kept = {name: np.load(out / "buffer" / f"{name}.npy") for name in ChunkBuffer.ARRAYS}
    assert ck["buffer"]["size"] * 8 == 32 and int(kept["valid"].sum()) == 32  # the BC and DAgger samples

    logs.clear()
    res = distill(DistillArgs(dagger_iterations=2, **kw), log=logs.append)  # one more iteration
    assert any("resumed" in m and "iteration 2" in m for m in logs)
    assert any("buffer resumed" in m and "32 samples" in m for m in logs)
    assert not any("refilled" in m for m in logs)
    rows = _rows(out / "progress.csv")
    assert [r["iteration"] for r in rows] == ["1", "2", "3"]
    assert int(rows[2]["buffer_samples"]) == 48  # what an uninterrupted run would hold: 32 kept + 16 new
    assert torch.load(out / "checkpoint.pt", weights_only=False)["iteration"] == 3
    assert res["env_steps"] == 32 + 16  # no refill pass, iteration 3 only
    ring = np.load(out / "buffer" / "proprio.npy")
    assert np.array_equal(ring[:4], kept["proprio"][:4])  # the old chunks are still there, the new ones after them

    assert is_distill_run(out)
    path = export_run(out, tmp_path / "pixel.onnx")
    pol = OnnxPolicy(str(path), threads=1)
    assert pol.kind == "pixel" and pol.hidden == 16
    tr = pol.meta["training"]
    assert tr["iterations"] == 3 and tr["teachers"][0]["awareness_reward"] is True and tr["gaps"] == ["hard"]
    pol.reset(2)
    a, c = pol({"image": np.full((2, *IMAGE_SHAPE), 5.0, np.float32), "proprio": np.zeros((2, 12), np.float32)})
    assert a.shape == (2, 4) and np.all(np.isfinite(c))
    # every iteration's student is kept (without the optimizer) and exports on its own
    snaps = sorted(p.name for p in (out / "snapshots").iterdir())
    assert snaps == ["iter_01.pt", "iter_02.pt", "iter_03.pt"]
    s1 = torch.load(out / "snapshots" / "iter_01.pt", weights_only=False)
    assert s1["iteration"] == 1 and "opt" not in s1
    assert any(not torch.equal(v, s1["student"][k]) for k, v in ck["student"].items())  # iteration 2 trained on
    assert is_distill_run(out / "snapshots" / "iter_01.pt")
    p1 = OnnxPolicy(str(export_run(out / "snapshots" / "iter_01.pt", tmp_path / "it1.onnx")), threads=1)
    assert p1.meta["training"]["iterations"] == 1

    from training.select_snapshot import select_snapshot

    res = select_snapshot(out, ["hard", "simple"], tmp_path / "best.onnx", episodes=4, first=2, log=lambda m: None)
    assert [r["iteration"] for r in res["snapshots"]] == [2, 3]
    assert set(res["best"]["success_rate"]) == {"hard", "simple"}
    best = max(res["snapshots"], key=lambda r: (r["mean_success_rate"], r["iteration"]))
    assert res["best"] == best
    assert OnnxPolicy(str(tmp_path / "best.onnx"), threads=1).meta["training"]["iterations"] == best["iteration"]
    # the mean of iterations 2-3 as the only candidate: exported with its sources named
    res = select_snapshot(out, ["hard"], tmp_path / "mean.onnx", episodes=4, averages=[2], singles=False,
                          log=lambda m: None)
    assert [r["snapshot"] for r in res["snapshots"]] == ["mean of iterations 2-3 (2)"]
    src = OnnxPolicy(str(tmp_path / "mean.onnx"), threads=1).meta["training"]["averaged_from"]
    assert [p.rsplit("/", 1)[1] for p in src] == ["iter_02.pt", "iter_03.pt"]
    with pytest.raises(ValueError, match="no snapshot"):
        select_snapshot(out, ["hard"], tmp_path / "x.onnx", episodes=4, averages=[9], log=lambda m: None)


def test_unified_student_splits_envs_between_teachers(teacher, tmp_path):
    args = DistillArgs(teacher=teacher, gaps="hard", teacher2=teacher, gaps2="simple", num_envs=3, chunk_len=4,
                       bc_steps=12, bc_epochs=1, dagger_iterations=1, steps_per_iter=24, beta0=0.0, epochs=1,
                       capacity=64, batch=2, max_episode_steps=3, out=str(tmp_path / "u"), **SMALL)
    groups = make_groups(args)
    assert [g.label for g in groups] == ["hard", "simple"]
    assert [g.env.num_envs for g in groups] == [2, 1] and groups[1].sl == slice(2, 3)
    assert groups[0].env.gapset.name == "hard" and groups[1].env.gapset.name == "simple"
    distill(args, log=lambda m: None)
    rows = _rows(tmp_path / "u" / "progress.csv")
    assert "success_rate_simple" in rows[0] and "normalized_return_hard" in rows[0]
    dagger = rows[1]  # beta 0: the student drives the episodes that start in this iteration
    assert float(dagger["beta"]) == 0.0 and int(dagger["episodes"]) >= 3
    assert dagger["success_rate_hard"] != "nan" and dagger["success_rate_simple"] != "nan"
    with pytest.raises(ValueError, match="go together"):
        make_groups(DistillArgs(teacher=teacher, teacher2=teacher))


def test_init_from_starts_from_the_earlier_student_and_keeps_its_lineage(teacher, tmp_path):
    from gaprt.policy import OnnxPolicy
    from training.averaging import average_to_file
    from training.export import export_run
    from training.model_card import write_card

    kw = dict(teacher=teacher, num_envs=2, chunk_len=4, bc_steps=8, bc_epochs=1, steps_per_iter=8, capacity=32,
              epochs=1, batch=2, max_episode_steps=6, dagger_iterations=1, **SMALL)
    distill(DistillArgs(out=str(tmp_path / "a"), **kw), log=lambda m: None)
    src = average_to_file(sorted((tmp_path / "a" / "snapshots").glob("iter_*.pt")), tmp_path / "avg.pt")
    src_state = torch.load(src, weights_only=False)["student"]

    # the network (weights and norm statistics) is the source's, tensor for tensor
    fresh = make_student(DistillArgs(**kw))
    lineage = init_student(fresh, DistillArgs(init_from=str(src), **kw))
    assert all(torch.equal(v, src_state[k]) for k, v in fresh.state_dict().items())
    assert lineage["path"] == str(src) and lineage["iterations"] == 2 and len(lineage["averaged_from"]) == 2
    assert lineage["teachers"][0]["path"] == teacher
    assert lineage["teachers"][0]["sha256"] == hashlib.sha256(open(teacher, "rb").read()).hexdigest()

    logs = []
    distill(DistillArgs(out=str(tmp_path / "b"), init_from=str(src), tilt_weights=(0, 0, 0, 1, 1, 1), **kw),
            log=logs.append)
    assert any("initialised from" in m for m in logs)
    ck = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert ck["init_from"]["path"] == str(src) and ck["args"]["tilt_weights"] == (0, 0, 0, 1, 1, 1)
    assert torch.load(tmp_path / "b" / "snapshots" / "iter_01.pt", weights_only=False)["init_from"] == ck["init_from"]
    tr = OnnxPolicy(str(export_run(tmp_path / "b", tmp_path / "b.onnx")), threads=1).meta["training"]
    assert tr["init_from"]["path"] == str(src) and tr["init_from"]["env_steps"] > 0
    card = write_card(str(tmp_path / "b.onnx"), {}, []).read_text()
    assert f"| started from 1 | {src}: 2 iterations" in card and f"taught by {teacher} (sha256 {lineage['teachers'][0]['sha256'][:12]}) on hard" in card
    # a resume keeps the lineage and ignores --init-from (the checkpoint holds the student)
    logs.clear()
    distill(DistillArgs(out=str(tmp_path / "b"), init_from="no/such/file", **{**kw, "dagger_iterations": 2}),
            log=logs.append)
    assert not any("initialised" in m for m in logs)
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)["init_from"] == ck["init_from"]

    # from the exported model: the same network, the lineage from its metadata
    from_onnx = make_student(DistillArgs(**kw))
    lineage = init_student(from_onnx, DistillArgs(init_from=str(tmp_path / "b.onnx"), **kw))
    for k, v in from_onnx.state_dict().items():  # ck: b's checkpoint when b.onnx was exported
        if not k.endswith(("var", "count")):
            assert torch.equal(v, ck["student"][k]), k
    assert lineage["path"] == str(tmp_path / "b.onnx") and lineage["iterations"] == 2
    assert lineage["sha256"] == hashlib.sha256((tmp_path / "b.onnx").read_bytes()).hexdigest()
    assert lineage["init_from"]["path"] == str(src) and lineage["teachers"][0]["path"] == teacher
    with pytest.raises(ValueError, match="--hidden 16"):
        other = {**kw, "hidden": 8}
        init_student(make_student(DistillArgs(**other)), DistillArgs(init_from=str(tmp_path / "b.onnx"), **other))
    with pytest.raises(FileNotFoundError, match="no such file"):
        init_student(make_student(DistillArgs(**kw)), DistillArgs(init_from=str(tmp_path / "nope.onnx"), **kw))
    with pytest.raises(FileNotFoundError, match="no distillation checkpoint"):
        init_student(make_student(DistillArgs(**kw)), DistillArgs(init_from=str(tmp_path / "nope"), **kw))
    with pytest.raises(ValueError, match="--hidden 16"):
        other = {**kw, "hidden": 8}
        init_student(make_student(DistillArgs(**other)), DistillArgs(init_from=str(src), **other))
    torch.save({"actor": {}}, tmp_path / "not_a_student.pt")
    with pytest.raises(ValueError, match="not a distillation checkpoint"):
        init_student(make_student(DistillArgs(**kw)), DistillArgs(init_from=str(tmp_path / "not_a_student.pt"), **kw))


def test_tilt_weights_reach_the_envs(teacher):
    groups = make_groups(DistillArgs(teacher=teacher, teacher2=teacher, gaps2="simple", num_envs=4,
                                     tilt_weights=(1, 1, 1, 2, 2, 4)))
    for g in groups:
        np.testing.assert_allclose(g.env.tilt_weights, [0.25, 0.25, 0.25, 0.5, 0.5, 1.0])
    assert make_groups(DistillArgs(teacher=teacher, num_envs=2))[0].env.tilt_weights is None
    with pytest.raises(ValueError, match="tilt weights"):
        make_groups(DistillArgs(teacher=teacher, num_envs=2, tilt_weights=(1, 1, 1)))


def _cli(argv):
    parser = argparse.ArgumentParser(prog="gaprt-train")
    add_parser(parser.add_subparsers(dest="command"))
    return parser, parser.parse_args(argv)


def test_cli_help_json_and_bad_inputs(teacher, tmp_path, capsys):
    parser, _ = _cli(["distill", "--teacher", teacher])
    with pytest.raises(SystemExit):
        parser.parse_args(["distill", "--help"])
    text = capsys.readouterr().out
    assert "DAgger" in text and "--teacher2" in text and "--noise" in text and "behaviour cloning" in text

    out = tmp_path / "cli"
    _, ns = _cli(["distill", "--teacher", teacher, "--out", str(out), "--num-envs", "2", "--chunk-len", "4",
                  "--bc-steps", "8", "--bc-epochs", "1", "--iterations", "0", "--capacity", "16", "--batch", "2",
                  "--hidden", "8", "--max-episode-steps", "6", "--threads", "1",
                  "--noise", "depth_m=0.01", "latency_steps=0,1", "--json"])
    assert ns.reexec is True
    assert run(ns) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["iterations"] == 1 and res["render_fps"] > 0 and res["last"]["phase"] == "bc"
    assert json.loads((out / "args.json").read_text())["noise"] == {"depth_m": 0.01, "latency_steps": [0, 1]}
    assert (out / "train.log").exists()

    _, ns = _cli(["distill", "--teacher", str(tmp_path / "missing.onnx"), "--out", str(out)])
    with pytest.raises(FileNotFoundError, match="no such teacher"):
        run(ns)
    _, ns = _cli(["distill", "--teacher", teacher, "--teacher-sees-noise", "--out", str(out)])
    assert run(ns) == 2 and "--teacher-sees-noise needs --noise" in capsys.readouterr().err
    _, ns = _cli(["distill", "--teacher", teacher, "--noise", "colour=1", "--out", str(out)])
    with pytest.raises(ValueError, match="unknown noise"):
        run(ns)
    for bad in (["--fail-weight", "0"], ["--fail-weight", "inf"], ["--self-reset", "1.5"], ["--self-reset", "-0.1"],
                ["--self-reset-m", "1.0", "0.5"], ["--self-reset-m", "0", "1"], ["--self-reset-uses", "0"]):
        _, ns = _cli(["distill", "--teacher", teacher, "--out", str(out), *bad])
        assert run(ns) == 2 and "--fail-weight must be" in capsys.readouterr().err, bad
    _, ns = _cli(["distill", "--teacher", teacher, "--out", str(out), "--self-reset", "1", "--self-reset-from", "last-pass"])
    assert run(ns) == 2 and "last-pass needs --teacher-cem" in capsys.readouterr().err
    for bad in (["--hopeless-weight", "0.5"], ["--hopeless-weight", "-1", "--teacher-cem", "16"]):
        _, ns = _cli(["distill", "--teacher", teacher, "--out", str(out), *bad])
        assert run(ns) == 2 and "--hopeless-weight needs --teacher-cem" in capsys.readouterr().err, bad
    _, ns = _cli(["distill", "--teacher", teacher, "--out", str(out), "--cem-mirror", "stuck"])
    assert run(ns) == 2 and "--cem-mirror needs --teacher-cem" in capsys.readouterr().err


def test_the_model_card_says_where_the_labels_came_from():
    from training.distill import training_metadata

    ck = {"args": {"gaps": "hard", "seed": 0, "teacher_lookahead": 0}, "iteration": 3, "env_steps": 10,
          "samples_trained": 5, "wall_s": 1.0}
    assert training_metadata(ck, "runs/x")["algorithm"].endswith("(teacher-labelled)")
    ck["args"]["teacher_lookahead"] = 32
    assert "from 1.5 m before the wall on, by a 32-candidate lookahead search" in training_metadata(ck, "runs/x")["algorithm"]
    ck["args"]["lookahead_near_m"] = 3.0
    assert "from 3 m before the wall on" in training_metadata(ck, "runs/x")["algorithm"]
    ck["args"].update(teacher_lookahead=0, teacher_cem=64, cem_replan_every=5)
    assert "by a CEM-MPC around the teacher (64 offset sequences per round, re-planned every 5 steps)" in \
        training_metadata(ck, "runs/x")["algorithm"]
    ck["args"].update(cem_knots=1, cem_knot_steps=80)
    assert "re-planned every 5 steps, 1 knot(s) of 80 steps)" in training_metadata(ck, "runs/x")["algorithm"]
    ck["args"].update(cem_rounds=12, cem_replan_rounds=3)
    assert "1 knot(s) of 80 steps, 12 rounds per first plan and 3 per re-plan)" in \
        training_metadata(ck, "runs/x")["algorithm"]
    ck["args"].update(cem_stop_clearance_m=0.02)
    assert "3 per re-plan, done at 2 cm of clearance)" in training_metadata(ck, "runs/x")["algorithm"]
    ck["args"].update(cem_mirror="stuck")
    assert "2 cm of clearance, and around its mirror image where a plan finds no pass)" in \
        training_metadata(ck, "runs/x")["algorithm"]
    ck["args"].update(cem_mirror="start")
    assert "and around its mirror image where an episode's first plan finds no pass)" in \
        training_metadata(ck, "runs/x")["algorithm"]
    ck["args"].update(cem_mirror="roll")
    assert ", around its mirror image where the gap is mirror-symmetric and rolled by > 0)" in \
        training_metadata(ck, "runs/x")["algorithm"]
    ck["args"].update(fail_weight=3.0, self_reset_prob=0.5, self_reset_m=[0.5, 1.5], self_reset_uses=4)
    assert ("; the samples of failed student flights weighted x3; the student's own informed reset (p 0.5, "
            "from 0.5-1.5 m before the wall, each state up to 4 times)") in training_metadata(ck, "runs/x")["algorithm"]
    ck["args"].update(hopeless_weight=0.0)
    assert "; the labels of plans that do not pass weighted x0; the samples of failed" in training_metadata(ck, "runs/x")["algorithm"]
    ck["args"].update(self_reset_from="last-pass")
    assert "informed reset (p 0.5, from the last state its plans passed from, each" in training_metadata(ck, "runs/x")["algorithm"]


def test_the_cem_teacher_labels_with_the_settings_asked(teacher, tmp_path, capsys):
    from training.sequence_cem import SequenceCEMTeacher

    g = make_groups(DistillArgs(teacher=teacher, num_envs=2, teacher_cem=16, cem_replan_every=10))[0]
    assert isinstance(g.teacher, SequenceCEMTeacher)
    assert (g.teacher.search.cfg.population, g.teacher.search.cfg.elites, g.teacher.search.cfg.replan_every) == (16, 2, 10)
    assert (g.teacher.search.cfg.knots, g.teacher.search.cfg.knot_steps) == (16, 5)
    g = make_groups(DistillArgs(teacher=teacher, num_envs=2, teacher_cem=16, cem_knots=1, cem_knot_steps=80))[0]
    assert (g.teacher.search.cfg.knots, g.teacher.search.cfg.knot_steps, g.teacher.search.cfg.replan_every) == (1, 80, 5)
    assert (g.teacher.search.cfg.iterations, g.teacher.search.cfg.replan_iterations) == (8, 2)
    _, ns = _cli(["distill", "--teacher", teacher, "--out", str(tmp_path / "y"), "--teacher-cem", "16",
                  "--cem-rounds", "12", "--cem-replan-rounds", "3"])
    g = make_groups(args_from_namespace(ns))[0]
    assert (g.teacher.search.cfg.iterations, g.teacher.search.cfg.replan_iterations) == (12, 3)
    assert g.teacher.search.cfg.stop_clearance_m == 0.01
    _, ns = _cli(["distill", "--teacher", teacher, "--out", str(tmp_path / "z"), "--teacher-cem", "16",
                  "--cem-stop-clearance", "0.02"])
    assert make_groups(args_from_namespace(ns))[0].teacher.search.cfg.stop_clearance_m == 0.02
    assert not make_groups(args_from_namespace(ns))[0].teacher.search.cfg.mirror
    _, ns = _cli(["distill", "--teacher", teacher, "--out", str(tmp_path / "m"), "--teacher-cem", "16", "--cem-mirror", "start"])
    assert make_groups(args_from_namespace(ns))[0].teacher.search.cfg.mirror == "start"
    for bad in (["--teacher-cem", "2"], ["--teacher-cem", "16", "--cem-replan-every", "0"],
                ["--teacher-cem", "16", "--cem-knots", "0"], ["--teacher-cem", "16", "--cem-knot-steps", "0"],
                ["--teacher-cem", "16", "--cem-rounds", "0"], ["--teacher-cem", "16", "--cem-replan-rounds", "0"],
                ["--teacher-cem", "16", "--cem-stop-clearance", "-0.01"],
                ["--teacher-cem", "16", "--cem-stop-clearance", "0.03"], ["--teacher-cem", "16", "--cem-stop-clearance", "nan"],
                ["--teacher-cem", "16", "--teacher-lookahead", "8"]):
        _, ns = _cli(["distill", "--teacher", teacher, "--out", str(tmp_path / "x"), *bad])
        assert run(ns) == 2 and "--teacher-cem needs" in capsys.readouterr().err


def test_the_lookahead_searches_from_the_distance_asked(teacher):
    from training.lookahead import LookaheadTeacher

    groups = make_groups(DistillArgs(teacher=teacher, num_envs=2, teacher_lookahead=4, lookahead_near_m=3.0))
    assert isinstance(groups[0].teacher, LookaheadTeacher)
    assert groups[0].teacher.search.cfg.near_m == 3.0 and groups[0].teacher.search.cfg.candidates == 4
    assert make_groups(DistillArgs(teacher=teacher, num_envs=2, teacher_lookahead=4))[0].teacher.search.cfg.near_m == 1.5
    with pytest.raises(ValueError, match="lookahead-near-m"):
        make_groups(DistillArgs(teacher=teacher, num_envs=2, teacher_lookahead=4, lookahead_near_m=0.0))


def test_the_student_driven_episodes_can_be_flown_by_the_mean_of_the_last_snapshots(teacher, tmp_path, monkeypatch,
                                                                                   capsys):
    from training.distill import driving_student

    flown = []
    collect = Collector.collect

    def recording(self, student, buffer, steps_per_env, beta):
        flown.append({k: v.clone() for k, v in student.state_dict().items()})
        return collect(self, student, buffer, steps_per_env, beta)

    monkeypatch.setattr(Collector, "collect", recording)
    out = tmp_path / "dm"
    kw = _tiny(teacher, out)
    distill(DistillArgs(dagger_iterations=2, drive_mean=2, **kw), log=lambda m: None)
    snap = [torch.load(out / "snapshots" / f"iter_0{i}.pt", weights_only=False)["student"] for i in (1, 2, 3)]
    assert len(flown) == 3  # behaviour cloning, DAgger 1 (one snapshot: the iterate), DAgger 2 (the mean of 1-2)
    for k, v in flown[1].items():
        assert torch.equal(v, snap[0][k]), k
    floats = [k for k, v in snap[0].items() if torch.is_floating_point(v)]
    for k in floats:
        assert torch.allclose(flown[2][k], (snap[0][k] + snap[1][k]) / 2, atol=1e-6), k
    assert any(not torch.equal(flown[2][k], snap[1][k]) for k in floats)  # not the latest iterate

    student = make_student(DistillArgs(**kw))
    student.load_state_dict(snap[2])
    assert driving_student(student, out, 3, 1) is student and driving_student(student, out, 1, 4) is student
    before = {k: v.clone() for k, v in student.state_dict().items()}
    driver = driving_student(student, out, 3, 2)  # the mean of 2-3
    for k in floats:
        assert torch.allclose(driver.state_dict()[k], (snap[1][k] + snap[2][k]) / 2, atol=1e-6), k
        assert torch.equal(student.state_dict()[k], before[k])  # the iterate trains on, untouched
    with pytest.raises(ValueError, match="drive-mean"):
        distill(DistillArgs(drive_mean=0, **{**kw, "out": str(tmp_path / "bad")}), log=lambda m: None)
    _, ns = _cli(["distill", "--teacher", teacher, "--drive-mean", "0", "--out", str(tmp_path / "bad")])
    assert run(ns) == 2 and "--drive-mean must be >= 1" in capsys.readouterr().err


def test_an_ema_of_the_weights_is_kept_saved_beside_each_snapshot_and_resumed(teacher, tmp_path, capsys):
    out = tmp_path / "ema"
    kw = _tiny(teacher, out, ema_decay=0.5)
    distill(DistillArgs(dagger_iterations=1, **kw), log=lambda m: None)
    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    updates = ck["ema"]["updates"]
    assert updates > 0
    snaps = {n: torch.load(out / "snapshots" / f"{n}.pt", weights_only=False) for n in ("iter_02", "ema_02")}
    ema_student, iterate = snaps["ema_02"]["student"], snaps["iter_02"]["student"]
    assert ema_student.keys() == iterate.keys() and snaps["ema_02"]["ema_updates"] == updates
    floats = [k for k, v in iterate.items() if torch.is_floating_point(v)]
    assert any(not torch.equal(ema_student[k], iterate[k]) for k in floats)  # the average, not the iterate
    for k, v in ck["ema"]["shadow"].items():
        assert torch.equal(ema_student[k], v), k
    student = make_student(DistillArgs(**kw))
    student.load_state_dict(ema_student)  # loads (and so exports) like a snapshot

    logs = []
    distill(DistillArgs(dagger_iterations=2, **kw), log=logs.append)  # resumes the EMA, does not restart it
    assert any(f"EMA of the weights resumed ({updates:,} updates" in m for m in logs), logs
    ck2 = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ck2["iteration"] == 3 and (out / "snapshots" / "ema_03.pt").is_file()
    assert ck2["ema"]["updates"] > updates
    from gaprt.policy import OnnxPolicy
    from training.export import export_run

    path = export_run(out / "snapshots" / "ema_03.pt", tmp_path / "ema.onnx")  # exports like a snapshot
    meta = OnnxPolicy(str(path), threads=1).meta["training"]
    assert meta["ema"] == {"decay": 0.5, "updates": ck2["ema"]["updates"]}
    from training.model_card import write_card

    assert "| weights | the exponential moving average of the weights over" in write_card(str(path), {}, []).read_text()

    with pytest.raises(ValueError, match="ema-decay"):
        distill(DistillArgs(**{**kw, "ema_decay": 1.0, "out": str(tmp_path / "bad")}), log=lambda m: None)
    _, ns = _cli(["distill", "--teacher", teacher, "--ema-decay", "-0.5", "--out", str(tmp_path / "bad")])
    assert run(ns) == 2 and "--ema-decay must be in [0, 1)" in capsys.readouterr().err


def test_buffer_fit_holds_chunks_out_and_reports_the_loss_on_both_sides(teacher, tmp_path, capsys):
    """scripts/buffer_fit.py: training on a run's kept buffer less a held-out share lowers the loss on
    the training chunks; with a zero step nothing moves; a run without a kept buffer is refused."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("buffer_fit", Path(__file__).resolve().parents[1] / "scripts" / "buffer_fit.py")
    bf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bf)
    run = tmp_path / "run"
    distill(DistillArgs(**_tiny(teacher, run, dagger_iterations=1)), log=lambda m: None)
    still = bf.fit(run, epochs=2, lr=0.0, held_out=0.25, log=lambda m: None)
    assert still["chunks"] == 4 and still["held_out_chunks"] == 1  # 32 samples in chunks of 8
    e = still["epochs"]
    assert len(e) == 3 and e[0]["train"] == pytest.approx(e[2]["train"]) and e[0]["held_out"] == pytest.approx(e[2]["held_out"])
    split = still["split"]
    assert not set(split["train"]) & set(split["held_out"]) and len(split["held_out"]) == 1
    assert sorted(split["train"] + split["held_out"]) == sorted(int(c) for c in ChunkBuffer.reopen(
        run / "buffer", torch.load(run / "checkpoint.pt", weights_only=False)["buffer"], SMALL["hidden"]).held())
    fitted = bf.fit(run, epochs=30, lr=3e-3, held_out=0.25, log=lambda m: None)
    assert fitted["epochs"][-1]["train"] < 0.8 * fitted["epochs"][0]["train"]  # it memorises its own chunks
    assert np.isfinite(fitted["epochs"][-1]["held_out"])
    with pytest.raises(ValueError, match="held-out"):
        bf.fit(run, held_out=1.0)
    torch.save({"weights": {}}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a student of this run's network"):
        bf.fit(run, init_from=tmp_path / "bad.pt", epochs=0)  # a checkpoint without a student
    capsys.readouterr()
    assert bf.main([str(run), "--epochs", "1", "--json"]) == 0
    assert [e["epoch"] for e in json.loads(capsys.readouterr().out)["epochs"]] == [0, 1]
    ram = tmp_path / "ram"
    distill(DistillArgs(**_tiny(teacher, ram, dagger_iterations=0, keep_buffer=False)), log=lambda m: None)
    with pytest.raises(FileNotFoundError, match="no kept buffer"):
        bf.fit(ram)


# --- the auxiliary gap-moment loss (--aux-weight) -----------------------------------------------
def test_gap_moments_are_the_centre_and_covariance_whatever_the_points_order():
    from training.student import GAP_CENTRE_SCALE_M, GAP_SPREAD_SCALE_M2, gap_moments

    rng = np.random.default_rng(0)
    # a 0.4 m x 0.2 m rectangle's corners, 3 m ahead (body FRD: x forward, y right, z down), long side along y
    pts = np.array([[[3.0, 0.2, 0.1], [3.0, -0.2, 0.1], [3.0, -0.2, -0.1], [3.0, 0.2, -0.1]]]) + [0.0, 0.5, -0.3]
    m = gap_moments(pts)
    assert m.shape == (1, 9) and m.dtype == np.float32
    np.testing.assert_allclose(m[0, :3] * GAP_CENTRE_SCALE_M, [3.0, 0.5, -0.3], atol=1e-6)
    # upper triangle xx, xy, xz, yy, yz, zz: the corners spread 0.2 m along y, 0.1 m along z, none along x
    np.testing.assert_allclose(m[0, 3:] * GAP_SPREAD_SCALE_M2, [0, 0, 0, 0.04, 0, 0.01], atol=1e-7)
    np.testing.assert_array_equal(gap_moments(pts[:, rng.permutation(4)]), m)  # order does not matter
    # the same rectangle rolled 180 deg about the wall normal (x): points swapped, the same target
    rolled = (pts - pts.mean(1, keepdims=True)) * [1, -1, -1] + pts.mean(1, keepdims=True)
    np.testing.assert_allclose(gap_moments(rolled), m, atol=1e-6)
    # rolled 45 deg: the spread shows in the yz term, shared equally by yy and zz
    r45 = np.array([[1, 0, 0], [0, np.cos(np.pi / 4), -np.sin(np.pi / 4)], [0, np.sin(np.pi / 4), np.cos(np.pi / 4)]])
    tilted = gap_moments((pts - pts.mean(1, keepdims=True)) @ r45.T)
    assert abs(tilted[0, 7]) > 0.4 and tilted[0, 6] == pytest.approx(tilted[0, 8])  # yz; yy == zz


def test_the_buffer_keeps_gap_moments_and_an_older_buffer_reopens_with_them_unknown(tmp_path):
    buf = ChunkBuffer(capacity_samples=4, chunk_len=2, hidden=4, path=tmp_path / "buf")
    rng = np.random.default_rng(0)
    aux = rng.normal(size=(1, 2, 9)).astype(np.float32)
    s0 = buf.add(*_chunks(rng, 1, 2), aux=aux)
    s1 = buf.add(*_chunks(rng, 1, 2))  # none given: unknown
    np.testing.assert_array_equal(buf.get(s0)["aux"].numpy(), aux)
    assert torch.isnan(buf.get(s1)["aux"]).all()
    buf.flush()
    state = buf.state_dict()
    (tmp_path / "buf" / "aux.npy").unlink()  # what a run older than the field kept
    old = ChunkBuffer.reopen(tmp_path / "buf", state, hidden=4)
    assert np.isnan(old.aux).all() and old.samples == 4
    s2 = old.add(*_chunks(rng, 1, 2), aux=aux)  # and it keeps them from then on
    np.testing.assert_array_equal(old.aux[s2], aux)


def test_the_auxiliary_head_is_trained_through_the_shared_network_and_left_out_of_the_export(tmp_path):
    from gaprt.policy import OnnxPolicy
    from training.distill import batch_loss, batch_losses, load_student_weights
    from training.export import export_pixel_policy
    from training.student import GAP_MOMENT_DIM

    plain, aux_student = make_student(dict(SMALL)), make_student(dict(SMALL, aux_weight=0.1))
    assert plain.aux_head is None and aux_student.aux_head is not None
    load_student_weights(aux_student, plain.state_dict())  # a student without the head starts one with it
    load_student_weights(plain, aux_student.state_dict())  # and the other way
    bad = {k.replace("gru.", "rnn."): v for k, v in plain.state_dict().items()}
    with pytest.raises(RuntimeError, match="rnn"):
        load_student_weights(aux_student, bad)
    buf = ChunkBuffer(capacity_samples=8, chunk_len=4, hidden=SMALL["hidden"])
    rng = np.random.default_rng(1)
    target = rng.normal(size=(2, 4, GAP_MOMENT_DIM)).astype(np.float32)
    target[1, 2:] = np.nan  # unknown steps are left out of the mean
    valid = np.ones((2, 4), bool)
    valid[0, 3] = False  # and so is a step never written, whatever its target holds
    slots = buf.add(*_chunks(rng, 2, 4), aux=target, valid=valid)
    b = buf.get(slots)
    parts = batch_losses(aux_student, b, aux=True)
    assert batch_losses(plain, b, aux=True)["aux"] is None and batch_losses(aux_student, b)["aux"] is None
    with torch.no_grad():
        _, _, y = aux_student.sequence(b["image"], b["proprio"], b["h0"], b["start"], outputs=True)
        known = torch.isfinite(b["aux"]).all(-1) & torch.from_numpy(valid)
        want = (aux_student.aux_head(y[known]) - b["aux"][known]).pow(2).mean()
    assert int(known.sum()) == 5
    torch.testing.assert_close(parts["aux"], want)
    torch.testing.assert_close(batch_loss(aux_student, b, 0.5), parts["label"] + 0.5 * parts["aux"])
    torch.testing.assert_close(batch_loss(aux_student, b), parts["label"])
    # the auxiliary term's gradient reaches the encoder (its purpose), and only the label term moves the action head
    aux_student.zero_grad()
    parts["aux"].backward()
    assert aux_student.encoder.fc.weight.grad.abs().sum() > 0
    assert all(p.grad is None or not p.grad.any() for p in aux_student.head.parameters())
    # the exported graph is the student without its head: the same actions, no extra output
    path = export_pixel_policy(aux_student, tmp_path / "aux.onnx", training={"algorithm": "test"})
    pol = OnnxPolicy(str(path), threads=1)
    assert [o.name for o in pol.session.get_outputs()] == [o.name for o in OnnxPolicy(
        str(export_pixel_policy(plain, tmp_path / "plain.onnx", training={"algorithm": "test"})), threads=1
    ).session.get_outputs()]
    import onnx

    assert not [t.name for t in onnx.load(str(path)).graph.initializer if "aux" in t.name]
    img = np.stack([np.full(IMAGE_SHAPE[1:], 4.0), np.zeros(IMAGE_SHAPE[1:])]).astype(np.float32)[None]
    pol.reset(1)
    a, _ = pol({"image": img, "proprio": np.zeros((1, 12), np.float32)})
    with torch.no_grad():
        want_a, _, _ = aux_student.step(torch.from_numpy(img), torch.zeros(1, 12), aux_student.initial_state(1))
    np.testing.assert_allclose(a, want_a.numpy(), atol=1e-5)


def test_a_run_with_the_auxiliary_loss_logs_it_and_names_it_in_the_model(teacher, tmp_path, capsys):
    from gaprt.policy import OnnxPolicy
    from training.export import export_run

    out = tmp_path / "aux"
    logs = []
    distill(DistillArgs(**_tiny(teacher, out, dagger_iterations=1, aux_weight=0.5)), log=logs.append)
    assert sum("auxiliary head alone, 2 epoch(s)" in m for m in logs) == 1  # warmed up once, before BC
    rows = _rows(out / "progress.csv")
    assert all(np.isfinite(float(r["aux_loss"])) and float(r["aux_loss"]) > 0 for r in rows)
    kept = np.load(out / "buffer" / "aux.npy")
    valid = np.load(out / "buffer" / "valid.npy")
    assert np.isfinite(kept[valid]).all() and np.abs(kept[valid]).max() > 0  # the collector wrote the targets
    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    assert any(k.startswith("aux_head.") for k in ck["student"])
    logs.clear()
    distill(DistillArgs(**_tiny(teacher, out, dagger_iterations=2, aux_weight=0.5)), log=logs.append)  # resumes
    assert any("resumed" in m for m in logs) and not any("auxiliary head alone" in m for m in logs)
    rows = _rows(out / "progress.csv")
    assert [r["iteration"] for r in rows] == ["1", "2", "3"] and np.isfinite(float(rows[2]["aux_loss"]))
    with pytest.raises(ValueError, match="started with --aux-weight"):
        distill(DistillArgs(**_tiny(teacher, out, dagger_iterations=3)), log=lambda m: None)
    pol = OnnxPolicy(str(export_run(out, tmp_path / "aux.onnx")), threads=1)
    assert "auxiliary loss" in pol.meta["training"]["algorithm"]
    plain = tmp_path / "plain"
    distill(DistillArgs(**_tiny(teacher, plain, dagger_iterations=0)), log=lambda m: None)
    assert "aux_loss" not in _rows(plain / "progress.csv")[0]  # older runs' columns stay as they were
    # the plain run's student starts a run with the head (and its buffer holds the targets too)
    res = distill(DistillArgs(**_tiny(teacher, tmp_path / "from_plain", dagger_iterations=0, aux_weight=0.5,
                                      init_from=str(plain))), log=lambda m: None)
    assert res["iterations"] == 1
    with pytest.raises(ValueError, match="aux-weight"):
        distill(DistillArgs(**_tiny(teacher, tmp_path / "neg", aux_weight=-1.0)), log=lambda m: None)
    _, ns = _cli(["distill", "--teacher", teacher, "--out", str(tmp_path / "n"), "--aux-weight", "-1"])
    capsys.readouterr()
    assert run(ns) == 2 and "--aux-weight must be finite and >= 0 (got -1.0)" in capsys.readouterr().err
    _, ns = _cli(["distill", "--teacher", teacher, "--out", str(tmp_path / "n"), "--aux-weight", "0.1",
                  "--aux-warmup-epochs", "-1"])
    assert run(ns) == 2 and "--aux-warmup-epochs >= 0 (got -1)" in capsys.readouterr().err
    assert not (tmp_path / "n").exists()  # refused before anything was made


def test_buffer_fit_trains_with_the_auxiliary_loss_where_the_buffer_has_its_targets(teacher, tmp_path):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("buffer_fit", Path(__file__).resolve().parents[1] / "scripts" / "buffer_fit.py")
    bf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bf)
    run = tmp_path / "run"
    distill(DistillArgs(**_tiny(teacher, run, dagger_iterations=1)), log=lambda m: None)
    res = bf.fit(run, epochs=20, lr=3e-3, held_out=0.25, aux_weight=1.0, log=lambda m: None)
    e = res["epochs"]
    assert res["aux_weight"] == 1.0 and e[-1]["train_aux"] < 0.5 * e[0]["train_aux"]  # the head learns
    assert "train_aux" not in bf.fit(run, epochs=0, held_out=0.25, log=lambda m: None)["epochs"][0]
    probe = bf.fit(run, epochs=3, lr=3e-3, held_out=0.25, probe=True, log=lambda m: None)
    assert probe["probe"] and probe["aux_weight"] == 1.0
    assert probe["epochs"][0]["train"] == pytest.approx(probe["epochs"][-1]["train"])  # the student is frozen
    assert probe["epochs"][-1]["train_aux"] < probe["epochs"][0]["train_aux"]  # only the head learns
    assert set(probe["held_out_r2"]["all"]) == {"samples", *bf.MOMENTS} and probe["held_out_r2"]["all"]["samples"] == 8
    with pytest.raises(ValueError, match="needs --aux-weight"):
        bf.fit(run, epochs=0, probe=True, aux_weight=0.0, held_out=0.25)
    buf_aux = run / "buffer" / "aux.npy"
    buf_aux.unlink()  # as if kept before the field: reopened with the targets unknown
    with pytest.raises(ValueError, match="no gap moments"):
        bf.fit(run, epochs=1, aux_weight=1.0, held_out=0.25)
    assert not buf_aux.exists()  # the script only reads another run's buffer


def test_the_auxiliary_head_warms_up_alone_and_leaves_the_student_as_it_was():
    from training.distill import buffer_losses, train_aux_head

    student = make_student(dict(SMALL, aux_weight=1.0))
    buf = ChunkBuffer(capacity_samples=64, chunk_len=4, hidden=SMALL["hidden"])
    rng = np.random.default_rng(0)
    buf.add(*_chunks(rng, 8, 4), aux=rng.normal(size=(8, 4, 9)).astype(np.float32))
    before = {k: v.clone() for k, v in student.state_dict().items()}
    l0 = buffer_losses(student, buf)
    res = train_aux_head(student, buf, 20, 4, rng, lr=1e-2)
    l1 = buffer_losses(student, buf)
    assert l1["aux"] < 0.7 * l0["aux"] and np.isfinite(res["aux_loss"])
    assert l1["label"] == pytest.approx(l0["label"])
    after = student.state_dict()
    assert all(torch.equal(after[k], v) for k, v in before.items() if not k.startswith("aux_head."))
    assert any(not torch.equal(after[k], v) for k, v in before.items() if k.startswith("aux_head."))
    assert all(p.requires_grad for p in student.parameters())  # unfrozen again for the joint training
    with pytest.raises(ValueError, match="no auxiliary head"):
        train_aux_head(make_student(dict(SMALL)), buf, 1, 4, rng)
    buf.add(*_chunks(rng, 8, 4))  # half the chunks without targets (a buffer kept before them, resumed)
    res = train_aux_head(student, buf, 2, 1, rng)  # batches of one chunk: each has a target, or is left out
    assert res["samples"] == 2 * 8 * 4


# --- a wider student grown from a narrower one (--grow) ------------------------------------------
def test_a_grown_student_computes_what_its_source_does_and_its_new_weights_learn():
    from training.student import chunk_losses, grow_student

    torch.manual_seed(0)
    src = make_student(dict(SMALL, aux_weight=1.0))
    for prm in src.parameters():  # not the near-zero output layer of a fresh network: a function worth keeping
        prm.data.normal_(0, 0.3)
    src.proprio_norm.mean.normal_()
    img = torch.rand(2, 5, *IMAGE_SHAPE) * 4
    img[:, :, 1] = (img[:, :, 1] > 2).float()
    pro, starts = torch.randn(2, 5, 12), torch.zeros(2, 5, dtype=torch.bool)
    starts[1, 2] = True
    h0 = torch.randn(1, 2, SMALL["hidden"]) * 0.5
    big = grow_student(src, (12, 16, 24, 20), 40, 24)
    assert big.hidden == 24 and big.encoder.out_dim == 40 and big.aux_head is not None
    with torch.no_grad():
        want, _, y_src = src.sequence(img, pro, h0, starts, outputs=True)
        h0_big = torch.nn.functional.pad(h0, (0, 24 - SMALL["hidden"]))  # the narrow state, the new units at rest
        got, _, y_big = big.sequence(img, pro, h0_big, starts, outputs=True)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(big.aux_head(y_big), src.aux_head(y_src), atol=1e-5, rtol=1e-5)
        assert y_big[..., SMALL["hidden"]:].abs().sum() > 0  # the new units are alive ...
    torch.testing.assert_close(big.proprio_norm.mean, src.proprio_norm.mean)
    loss = chunk_losses(big, img, pro, torch.zeros(2, 5, 4), starts, torch.ones(2, 5, dtype=torch.bool), h0_big)["label"]
    loss.backward()
    g = big.gru.weight_hh_l0.grad  # ... and what the old units hear from them has a gradient
    assert g[:SMALL["hidden"], SMALL["hidden"]:].abs().sum() > 0
    assert big.head[0].weight.grad[:, SMALL["hidden"]:].abs().sum() > 0
    assert torch.equal(grow_student(src).state_dict()["gru.weight_hh_l0"], src.state_dict()["gru.weight_hh_l0"])
    with pytest.raises(ValueError, match="at least the source's"):
        grow_student(src, (4, 16, 16, 16))


def test_init_from_a_narrower_student_grows_it_with_grow_and_refuses_it_without(teacher, tmp_path):
    from training.student import count_parameters

    small = tmp_path / "small"
    distill(DistillArgs(**_tiny(teacher, small, dagger_iterations=0)), log=lambda m: None)
    wide = dict(_tiny(teacher, tmp_path / "wide", dagger_iterations=0, init_from=str(small)),
                channels=(8, 16, 24, 24), feature_dim=48, hidden=24)
    with pytest.raises(ValueError, match="pass --grow"):
        distill(DistillArgs(**wide), log=lambda m: None)
    logs = []
    distill(DistillArgs(**wide, grow=True), log=logs.append)
    ck = torch.load(tmp_path / "wide" / "checkpoint.pt", weights_only=False)
    assert ck["init_from"]["grown_from"] == {"hidden": 16, "channels": [8, 16, 16, 16], "feature_dim": 32, "head": [32]}
    assert ck["student"]["gru.weight_hh_l0"].shape == (3 * 24, 24)
    grown = make_student(ck["args"])
    assert count_parameters(grown) > count_parameters(make_student(dict(SMALL)))
    # the grown start computes what its source does, from a checkpoint and from an exported ONNX file alike
    from training.distill import init_student, load_student
    from training.export import export_run

    src, _ = load_student(small)
    onnx_src = export_run(small, tmp_path / "small.onnx")
    img = torch.rand(2, 3, *IMAGE_SHAPE) * 4
    pro = torch.randn(2, 3, 12)
    for origin in (str(small), str(onnx_src)):
        start = make_student(DistillArgs(**dict(wide, init_from=origin), grow=True))
        lineage = init_student(start, DistillArgs(**dict(wide, init_from=origin), grow=True))
        assert lineage["grown_from"]["hidden"] == 16 and start.hidden == 24
        with torch.no_grad():
            torch.testing.assert_close(start.sequence(img, pro)[0], src.sequence(img, pro)[0], atol=1e-5, rtol=1e-5)
    narrower = dict(wide, out=str(tmp_path / "narrow"), init_from=str(tmp_path / "wide"), hidden=8, grow=True)
    with pytest.raises(ValueError, match="only widens.*pass e.g. --hidden 24"):  # grow only widens
        distill(DistillArgs(**narrower), log=lambda m: None)
    # buffer_fit trains the grown network from the same losses
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("buffer_fit", Path(__file__).resolve().parents[1] / "scripts" / "buffer_fit.py")
    bf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bf)
    plain = bf.fit(small, epochs=0, held_out=0.5, log=lambda m: None)
    wider = bf.fit(small, epochs=1, held_out=0.5, grow={"channels": (8, 16, 24, 24), "hidden": 24}, log=lambda m: None)
    assert wider["epochs"][0]["held_out"] == pytest.approx(plain["epochs"][0]["held_out"], rel=1e-4)
    assert wider["parameters"] > plain["parameters"] and len(wider["epochs"]) == 2
    with pytest.raises(ValueError, match="--probe reads the student as it is"):
        bf.fit(small, epochs=0, held_out=0.5, probe=True, grow={"hidden": 24})


def test_grow_without_a_source_is_refused(teacher, tmp_path, capsys):
    _, ns = _cli(["distill", "--teacher", teacher, "--out", str(tmp_path / "g"), "--grow", "--hidden", "256"])
    assert run(ns) == 2 and "--grow grows the student of --init-from" in capsys.readouterr().err
    assert not (tmp_path / "g").exists()


def test_a_mirror_cem_run_logs_its_side_switches(teacher, tmp_path):
    """Plumbing: the option reaches a run, which logs the column (how many switch is the CEM's test)."""
    out = tmp_path / "mirror"
    distill(DistillArgs(**_tiny(teacher, out, dagger_iterations=1, teacher_cem=4, cem_knots=1, cem_knot_steps=8,
                                cem_mirror="stuck")), log=lambda m: None)
    with open(out / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and all(int(r["side_switches"]) >= 0 for r in rows)
    with pytest.raises(ValueError, match="cem_mirror .* needs a CEM teacher"):
        distill(DistillArgs(**_tiny(teacher, tmp_path / "no_cem", cem_mirror="start")), log=lambda m: None)


def test_the_mirror_side_collector_flies_stores_and_labels_mirrored_episodes_in_the_students_frame(teacher):
    """--mirror-side: the side is latched from each episode's first frame as the wrapped graph does; a
    mirrored episode's stored image has its columns reversed and its proprioception mirrored, its label
    is the teacher's mirror image, and the env flies the student's action reflected (so the next stored
    proprioception holds the student's own action as its last action)."""
    from training.mirror_side import GapAxis
    from training.symmetry import PROPRIO_SIGN, mirror_action, mirror_obs
    from gaprt.contract import PROPRIO_SLICES

    torch.manual_seed(0)
    args = DistillArgs(teacher=teacher, gaps="hard", num_envs=8, chunk_len=4, max_episode_steps=30,
                       mirror_side="positive", **SMALL)
    groups = make_groups(args)
    student = make_student(args)
    for p in student.head.parameters():
        p.data.normal_(0, 0.3)
    buf = ChunkBuffer(64, 4, args.hidden)
    col = Collector(groups, args.hidden, np.random.default_rng(0), mirror_side="positive")
    col.reset(0, beta=0.0)  # the student drives
    obs0 = {k: v.copy() for k, v in col.obs[0].items()}
    with torch.no_grad():
        angle, _ = GapAxis()(torch.from_numpy(obs0["image"]))
    side = angle.numpy() > 0
    assert side.any() and not side.all()
    st = col.collect(student, buf, 4, beta=0.0)
    np.testing.assert_array_equal(col.side, side)  # latched at the first frame, kept
    b = buf.get(np.sort(st["slots"]))
    order = np.argsort(np.argsort(st["slots"]))  # get() sorts its chunks; back to env order
    img, pro, lab = (b[k].numpy()[order] for k in ("image", "proprio", "label"))
    want_img = np.where(side[:, None, None, None], obs0["image"][..., ::-1], obs0["image"])
    np.testing.assert_allclose(img[:, 0], want_img, atol=1e-3)  # depth stored in mm
    want_pro = np.where(side[:, None], obs0["proprio"] * PROPRIO_SIGN, obs0["proprio"]).astype(np.float32)
    np.testing.assert_allclose(pro[:, 0], want_pro, atol=1e-6)
    own = groups[0].teacher(obs0)[0]
    gp, pr = mirror_obs(obs0["gap_points"], obs0["proprio"])
    other = groups[0].teacher({"gap_points": gp, "proprio": pr})[0]  # the mirror image, in the student's frame
    np.testing.assert_allclose(lab[:, 0], np.where(side[:, None], other, own), atol=1e-6)
    assert np.abs(other - mirror_action(own)).max() > 1e-3  # not the teacher's own action mirrored
    with torch.no_grad():
        a0, _, _ = student.step(torch.from_numpy(np.ascontiguousarray(want_img)), torch.from_numpy(want_pro),
                                torch.zeros(1, 8, args.hidden))  # what the collector fed it (depth unrounded)
    np.testing.assert_allclose(pro[:, 1, PROPRIO_SLICES["last_action"]], a0.numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="mirror_side fixes the sides itself"):
        distill(DistillArgs(teacher=teacher, out="/tmp/never", mirror_side="positive", cem_mirror="roll",
                            teacher_cem=16, **SMALL), log=lambda m: None)


def test_a_mirror_side_run_plans_the_cem_on_the_collectors_sides_and_exports_the_student_wrapped(teacher, tmp_path):
    """With a CEM teacher the collector's sides are the CEM's (its roll rule replaced by the latch), and
    `export` of the run writes the mirror-side graph (the recurrent state 2 wider) the runtime loads."""
    from gaprt.policy import OnnxPolicy
    from training.export import export_run

    args = DistillArgs(teacher=teacher, gaps="hard", num_envs=8, chunk_len=4, max_episode_steps=30, teacher_cem=4,
                       cem_knots=1, cem_knot_steps=8, mirror_side="positive", **SMALL)
    groups = make_groups(args)
    assert groups[0].teacher.search.cfg.mirror == "roll"
    col = Collector(groups, args.hidden, np.random.default_rng(0), mirror_side="positive")
    col.reset(0, beta=1.0)  # the teacher drives
    col.collect(make_student(args), ChunkBuffer(64, 4, args.hidden), 4, beta=1.0)
    assert col.side.any() and not col.side.all()
    np.testing.assert_array_equal(groups[0].teacher.search.mirrored, col.side)
    out = tmp_path / "ms"
    distill(DistillArgs(**_tiny(teacher, out, dagger_iterations=1, teacher_cem=4, cem_knots=1, cem_knot_steps=8,
                                mirror_side="positive")), log=lambda m: None)
    pol = OnnxPolicy(str(export_run(out, tmp_path / "ms.onnx")))
    assert pol.hidden == SMALL["hidden"] + 2
    assert pol.meta["training"]["mirror_side"]["mirror"] == "positive"
    assert "in the mirror-side frame" in pol.meta["training"]["algorithm"]


def test_the_mirror_side_collector_flies_a_teacher_driven_mirrored_episode_as_the_teachers_mirror_image(teacher):
    """beta = 1: the env flies the label reflected, so the next stored last action (student frame) is the
    stored label; and an episode whose first frame shows no gap latches at its first frame that does."""
    from gaprt.contract import PROPRIO_SLICES

    args = DistillArgs(teacher=teacher, gaps="hard", num_envs=8, chunk_len=4, max_episode_steps=30,
                       mirror_side="positive", **SMALL)
    groups = make_groups(args)
    col = Collector(groups, args.hidden, np.random.default_rng(0), mirror_side="positive")
    col.reset(0, beta=1.0)
    buf = ChunkBuffer(64, 4, args.hidden)
    st = col.collect(make_student(args), buf, 4, beta=1.0)
    assert col.side.any() and not col.side.all()
    b = buf.get(np.sort(st["slots"]))
    order = np.argsort(np.argsort(st["slots"]))
    pro, lab = b["proprio"].numpy()[order], b["label"].numpy()[order]
    np.testing.assert_allclose(pro[:, 1:, PROPRIO_SLICES["last_action"]], lab[:, :-1], atol=1e-6)
    # the late latch
    img = col._cat("image").copy()
    blind = img.copy()
    blind[:, 1] = 1.0
    col.start[:] = True
    col._latch_sides(blind)
    assert not col.latched.any() and not col.side.any()
    col.start[:] = False
    col._latch_sides(img)
    assert col.latched.all() and col.side.any()
