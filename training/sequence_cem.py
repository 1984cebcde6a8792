"""The cross-entropy method over a flight's action offsets around a point teacher (session 21).

A search through the simulator, like ``training.lookahead``: the teacher flies copies of an
episode (``GapVecEnv.copy_state_from``, a ghost wall) with its action plus a piecewise-constant
offset sequence (``knots`` values of 4 normalised offsets, each held ``knot_steps`` control steps;
the teacher alone after them), and the cross-entropy method picks the sequence whose flight scores
best (``training.lookahead.flight_scores``: pass + w_margin x clip(clearance / 2 cm, -1, 1); with
``w_effort``, minus w_effort x the sequence's mean squared offset in units of sigma^2: of the flights
that pass with the same clipped clearance the smallest correction wins instead of the first one
sampled, but the penalty is traded against the score, not only a tie-break: a first-round sample
costs ~w_effort, so at 1.0 a pass can lose to a near miss of the teacher alone, and the guarantees
below hold for the penalised score only; measured in session 22: 91% -> 89% of `hard` at 1.0). The
teacher alone and the best sequence so far are always candidates, so in the deterministic
simulator it passes every episode the teacher passes. Planned once at an episode's start it is an
existence test (scripts/sequence_cem.py); re-planned every few steps from the current state,
warm-started from the rest of the last plan, it is an MPC that can label the states another policy
flew into (``SequenceCEMTeacher``, ``gaprt-train distill --teacher-cem``).

It uses the simulator as a model, so it is a teacher for distillation and an upper reference, not
something that ships.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_bridge.env import EnvConfig, GapVecEnv

from .lookahead import flight_scores, ghost_copies
from .symmetry import act_mirrored


MIRROR_RULES = ("", "start", "stuck", "roll")  # CEMConfig.mirror


@dataclass
class CEMConfig:
    population: int = 128  # offset sequences flown per episode and round (the teacher's and the best included)
    iterations: int = 8  # rounds
    elites: int = 16  # sequences the Gaussian is refitted to
    knots: int = 16  # offset values per sequence (4 each, normalised action units)
    knot_steps: int = 5  # control steps each value is held
    sigma: float = 0.1  # the Gaussian's initial std (normalised action units; the action is in [-1, 1])
    sigma_min: float = 0.01  # floor of the refitted std
    smoothing: float = 0.2  # new = (1 - smoothing) x refit + smoothing x old, for mean and std
    horizon: int = 200  # control steps a copy flies at most
    w_margin: float = 0.5
    margin_scale_m: float = 0.02
    w_effort: float = 0.0  # the choice among sequences subtracts w_effort x mean(offset^2) / sigma^2 (a trade-off, see above)
    stop_clearance_m: float = 0.01  # an episode whose best flight passes with this clearance is done
    max_copies: int = 16384  # copies flown at once (memory)
    replan_every: int = 0  # control steps between re-plans from the current state (0: plan once, at the start;
    # not a multiple of knot_steps: each re-plan re-anchors the knot flown now, session 23's few long knots)
    replan_iterations: int = 2  # rounds of a re-plan, started from the rest of the last plan
    replan_sigma: float = 0.05  # the std a re-plan's Gaussian starts from
    mirror: str = ""  # "start": where an episode's first plan finds no pass, plan it afresh around the teacher's
    # mirror image (it flies the task's reflection y -> -y, training.symmetry) and fly that side if it passes;
    # "stuck": the same wherever a (re-)plan finds no pass, mid-flight too; "roll": the side fixed by the task, the
    # mirror image where the gap's geometry is mirror-symmetric and its roll > 0, the teacher elsewhere (never
    # switched: both halves of the roll range fly as the teacher flies the negative one); "": the teacher's side only
    seed: int = 0


class SequenceCEM:
    """A point teacher ``act(obs) -> actions [n, 4]`` (normalised) plus, per episode, the offset
    sequence the cross-entropy method found from its first step; for ``training.evaluate.run_episodes``.
    With ``replan_every`` > 0 it is an MPC: every that many steps the rest of an episode's plan
    (shifted to start now) seeds ``replan_iterations`` more rounds from the current state, so it
    can label states that another policy flew into. ``scores`` holds each episode's last best
    score (``flight_scores``: > 1 is a pass), ``rounds`` the rounds it was optimised in all.

    With ``mirror`` there are two bases: the teacher, and its mirror image (the teacher asked about
    the reflected observation, its action reflected back: ``training.symmetry``). Near 90 deg of bank
    they bank opposite ways, and each passes steep gaps the other does not (session 30). An episode
    starts on the teacher's side; where a plan made from scratch (``mirror="start"``: at the
    episode's start, or after ``reset(mask)`` mid-episode) or any (re-)plan (``"stuck"``) finds no
    pass, the other side is planned afresh from that state (``iterations`` rounds) and, if it finds
    a pass, the episode flies that side (``mirrored`` [n] says which; ``switched`` counts the
    changes); with ``"stuck"`` it may change back the same way. With ``"roll"`` the side is not
    searched for but fixed by the task, so a learner can tell it from what it sees: an episode flies
    around the mirror image where its gap is mirror-symmetric (:attr:`Gap.mirror_symmetric`) and
    rolled by > 0, around the teacher elsewhere (session 31: the teacher passes more of the steep gaps
    rolled < 0, and this expert flies the reflection of that half on the other). The base must be a
    point teacher: only ``gap_points`` and ``proprio`` are mirrored."""

    pixels = False

    def __init__(self, act, config: CEMConfig | None = None, env_config: EnvConfig | None = None):
        self.act = act
        self.cfg = config or CEMConfig()
        c = self.cfg
        if c.population < 3 or not 1 <= c.elites <= c.population or c.knots < 1 or c.knot_steps < 1 or c.sigma <= 0:
            raise ValueError("CEM needs population >= 3, 1 <= elites <= population, knots >= 1, "
                             "knot_steps >= 1 and sigma > 0")
        if c.mirror not in MIRROR_RULES:
            raise ValueError(f"mirror must be one of {MIRROR_RULES}, got {c.mirror!r}")
        if c.replan_every < 0 or (c.replan_every and c.replan_iterations < 1):
            raise ValueError("replan_every must be 0 (plan once) or > 0 with replan_iterations >= 1")
        self.env_config = env_config or EnvConfig()
        self.rng = np.random.default_rng(c.seed)
        self.searched = 0  # (re-)plans made
        self.changed = 0  # of them, those where a sequence other than the incumbent won
        self.switched = 0  # episodes put on the other side (with mirror)
        # mirror="roll": (env, idx) -> the side [len(idx)] of a new episode (True: the mirror image); a caller
        # that fixes the sides itself (distill --mirror-side) puts its own rule here
        self.side_rule = self.side_by_roll
        self.reset(0)

    def reset(self, n: int, mask=None) -> None:
        if mask is None or len(self.planned) != n:
            self.plan = np.zeros((n, self.cfg.knots, 4))
            self.t0 = np.zeros(n, dtype=np.int64)  # the episode step each plan starts at
            self.planned = np.zeros(n, dtype=bool)
            self.scores = np.full(n, np.nan)
            self.rounds = np.zeros(n, dtype=np.int64)
            self.mirrored = np.zeros(n, dtype=bool)  # flying around the teacher's mirror image
        else:
            self.plan[mask], self.t0[mask], self.planned[mask] = 0.0, 0, False
            self.scores[mask], self.rounds[mask], self.mirrored[mask] = np.nan, 0, False

    def base_actions(self, obs: dict, env: GapVecEnv, mirrored: np.ndarray) -> np.ndarray:
        """The base's actions [N, 4] on ``env``'s active rows (zeros elsewhere: a frozen copy's action
        is never used, and the forward pass is most of a search's cost): the teacher's, or where
        ``mirrored`` [N] its mirror image's, in one forward pass."""
        live = np.flatnonzero(env._active)
        out = np.zeros((env.num_envs, 4))
        if not len(live):
            return out
        rows = (lambda x: x) if len(live) == env.num_envs else (lambda x: x[live])  # no copy when all fly
        out[live] = act_mirrored(self.act, rows(obs["gap_points"]), rows(obs["proprio"]), rows(mirrored))
        return out

    @staticmethod
    def side_by_roll(env: GapVecEnv, idx: np.ndarray) -> np.ndarray:
        """The ``"roll"`` rule's side [len(idx)] of ``env``'s envs ``idx``: True (the mirror image)
        where the gap is mirror-symmetric and its roll about the wall normal is > 0 rad."""
        symmetric = np.array([g.mirror_symmetric for g in env.gapset.gaps])
        return symmetric[env.gap_index[idx]] & (env.roll[idx] > 0.0)

    def offsets_at(self, plan: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """The offsets [n, 4] that ``plan`` [n, knots, 4] holds ``steps`` [n] control steps after it
        starts (zero after its last knot)."""
        k = steps // self.cfg.knot_steps
        inside = (k >= 0) & (k < self.cfg.knots)
        out = np.zeros((len(steps), 4))
        out[inside] = plan[np.flatnonzero(inside), k[inside]]
        return out

    def __call__(self, obs: dict, env: GapVecEnv) -> np.ndarray:
        return self.act_and_label(obs, env)[0]

    def act_and_label(self, obs: dict, env: GapVecEnv) -> tuple[np.ndarray, np.ndarray]:
        """(the action, the same as a label for imitation) [N, 4]: the teacher's plus the offset
        its episode's plan holds now, planned or re-planned first where it is due."""
        c = self.cfg
        if len(self.planned) != env.num_envs:
            self.reset(env.num_envs)
        cold = np.flatnonzero(env._active & (~self.planned | (env.steps < self.t0) | (env.steps == 0)))
        fresh = np.zeros(len(self.planned), dtype=bool)
        fresh[cold] = True
        self.mirrored[cold] = self.side_rule(env, cold) if c.mirror == "roll" else False  # a new episode's side
        warm = (np.flatnonzero(env._active & ~fresh & (env.steps - self.t0 >= c.replan_every))
                if c.replan_every else np.zeros(0, dtype=np.int64))
        per = max(1, c.max_copies // c.population)
        for idx, warm_start in ((cold, False), (warm, True)):
            for s in range(0, len(idx), per):
                self._optimise(env, idx[s:s + per], warm_start)
        if c.mirror in ("start", "stuck"):  # the other side, planned afresh where this one found no pass now
            stuck = np.concatenate([cold, warm]) if c.mirror == "stuck" else cold
            stuck = stuck[~(self.scores[stuck] > 1.0)]
            for s in range(0, len(stuck), per):
                self._try_other_side(env, stuck[s:s + per])
        act = np.clip(self.base_actions(obs, env, self.mirrored) + self.offsets_at(self.plan, env.steps - self.t0),
                      -1.0, 1.0)
        return act, act.copy()

    def _scores(self, env: GapVecEnv, idx: np.ndarray, t0: np.ndarray, seq: np.ndarray,
                mirrored: np.ndarray) -> np.ndarray:
        """Scores [m, K] of the offset sequences ``seq`` [m, K, knots, 4] flown from ``env``'s envs
        ``idx`` [m], whose plans start at step ``t0`` [m], in ghost-wall copies, around the teacher
        or (``mirrored`` [m]) its mirror image."""
        c, (m, K) = self.cfg, seq.shape[:2]
        copies, cobs = ghost_copies(env, np.repeat(idx, K), self.env_config)
        flat, rel0, side = seq.reshape(m * K, c.knots, 4), np.repeat(t0, K), np.repeat(mirrored, K)

        def base(o, e):
            return np.clip(self.base_actions(o, e, side) + self.offsets_at(flat, e.steps - rel0), -1.0, 1.0)

        return flight_scores(copies, cobs, base, np.zeros((m * K, 4)), 0, c.horizon,
                             c.w_margin, c.margin_scale_m).reshape(m, K)

    def _effort(self, seq: np.ndarray) -> np.ndarray:
        """The effort penalty [m, K] of offset sequences [m, K, knots, 4]: w_effort x mean(offset^2) / sigma^2."""
        if not self.cfg.w_effort:
            return np.zeros(seq.shape[:2])
        return self.cfg.w_effort * np.mean(seq ** 2, axis=(-2, -1)) / self.cfg.sigma ** 2

    def _optimise(self, env: GapVecEnv, idx: np.ndarray, warm_start: bool) -> None:
        """Plan (or, ``warm_start``, re-plan from the rest of their plans) the envs ``idx`` from now,
        each on its side."""
        best, best_raw, rounds, t0, changed = self._search(env, idx, warm_start, self.mirrored[idx])
        self.plan[idx], self.t0[idx], self.planned[idx] = best, t0, True
        self.scores[idx] = best_raw
        self.rounds[idx] += rounds
        self.searched += len(idx)
        self.changed += int(changed.sum())

    def _try_other_side(self, env: GapVecEnv, idx: np.ndarray) -> None:
        """Plan the envs ``idx`` afresh on their other side; those whose plan there passes switch (a
        changed plan of the search already counted in ``searched``)."""
        other = ~self.mirrored[idx]
        best, best_raw, rounds, t0, _ = self._search(env, idx, False, other)
        self.rounds[idx] += rounds
        win = best_raw > 1.0
        j = idx[win]
        self.plan[j], self.t0[j], self.scores[j], self.mirrored[j] = best[win], t0[win], best_raw[win], other[win]
        self.switched += len(j)
        self.changed += len(j)

    def _search(self, env: GapVecEnv, idx: np.ndarray, warm_start: bool, mirrored: np.ndarray):
        """The CEM from now for the envs ``idx`` around the teacher or (``mirrored`` [m]) its mirror
        image, from the rest of their plans (``warm_start``) or from zero: (best sequences [m, knots,
        4], their scores [m], rounds flown [m], the step they start at [m], whether a sequence other than
        the incumbent won [m]). The incumbent (the rest of the plan, or the teacher alone) is flown
        first, by itself: an episode it already flies through with ``stop_clearance_m`` costs one copy,
        not a population."""
        c, m, P = self.cfg, len(idx), self.cfg.population
        t0 = env.steps[idx].copy()
        if warm_start:  # the rest of the plan, shifted to start now
            # replan_every a multiple of knot_steps: an exact continuation; otherwise the knot flown now
            # is re-anchored to start now (held knot_steps more steps), the rest follows it
            if not c.replan_every % c.knot_steps and np.any((t0 - self.t0[idx]) % c.knot_steps):
                raise RuntimeError("a re-plan between two knots: call act_and_label at every control step")
            shift = (t0 - self.t0[idx]) // c.knot_steps
            k = np.arange(c.knots)[None] + shift[:, None]
            mean = np.where((k < c.knots)[..., None], self.plan[idx[:, None], np.minimum(k, c.knots - 1)], 0.0)
            iterations, sigma = c.replan_iterations, c.replan_sigma
        else:
            mean, iterations, sigma = np.zeros((m, c.knots, 4)), c.iterations, c.sigma
        std = np.full((m, c.knots, 4), sigma)
        best, mean0 = mean.copy(), mean.copy()
        best_raw = self._scores(env, idx, t0, best[:, None], mirrored)[:, 0]  # the flight's score
        best_score = best_raw - self._effort(best[:, None])[:, 0]  # what the choice compares
        stop = 1.0 + c.w_margin * min(1.0, c.stop_clearance_m / c.margin_scale_m)
        live = best_raw < stop  # done once a flight passes well (whatever its effort)
        rounds = np.zeros(m, dtype=np.int64)
        for it in range(iterations):
            L = np.flatnonzero(live)
            if not len(L):
                break
            seq = mean[L, None] + std[L, None] * self.rng.normal(size=(len(L), P, c.knots, 4))
            seq[:, 0] = 0.0 if it == 0 else mean[L]  # the teacher alone first, then the mean
            seq[:, 1] = best[L]
            seq = np.clip(seq, -2.0, 2.0)
            raw = self._scores(env, idx[L], t0[L], seq, mirrored[L])
            score = raw - self._effort(seq)
            rounds[L] += 1
            top = np.argsort(-score, axis=1)[:, :c.elites]
            b = top[:, 0]
            sb = score[np.arange(len(L)), b]
            better = sb > best_score[L]
            best[L[better]] = seq[better, b[better]]
            best_score[L[better]] = sb[better]
            best_raw[L[better]] = raw[better, b[better]]
            el = np.take_along_axis(seq, top[:, :, None, None], axis=1)
            mean[L] = (1 - c.smoothing) * el.mean(1) + c.smoothing * mean[L]
            std[L] = np.maximum((1 - c.smoothing) * el.std(1) + c.smoothing * std[L], c.sigma_min)
            live[L] = best_raw[L] < stop
        return best, best_raw, rounds, t0, np.any(best != mean0, axis=(1, 2))


class SequenceCEMTeacher:
    """A point teacher (``gaprt.policy.OnnxPolicy``: obs -> (action, command)) whose labels come from
    the CEM-MPC around it on the env it labels (an env with autoreset: an episode that restarts is
    planned afresh). ``path`` and ``meta`` are the teacher's, for the run's records. The plans fly exact
    copies of the env's true state; on an env with sensor noise or latency, give it the clean
    observation (``*_clean``, as ``distill`` does): it is a privileged teacher."""

    def __init__(self, policy, env: GapVecEnv, config: CEMConfig | None = None):
        cfg = config or CEMConfig(replan_every=5)
        if cfg.replan_every < 1:
            raise ValueError("a CEM teacher labels states another policy flew into: it needs replan_every >= 1")
        self.policy, self.env = policy, env
        self.path, self.meta = policy.path, policy.meta
        self.search = SequenceCEM(lambda obs: np.asarray(policy(obs)[0], dtype=np.float64), cfg)
        self.search.reset(env.num_envs)

    def __call__(self, obs: dict) -> tuple[np.ndarray, None]:
        return self.search.act_and_label(obs, self.env)[1].astype(np.float32), None

    def plan_passes(self) -> np.ndarray:
        """[N] bool: the env's plan in force (made at most ``replan_every`` steps back) scores a pass."""
        s = self.search
        return s.planned & (s.scores > 1.0)

    def passing_plans(self) -> np.ndarray:
        """[N] bool: the env's plan was made at its present step (after this step's call) and scores a pass."""
        s = self.search
        return s.planned & (s.t0 == self.env.steps) & (s.scores > 1.0)

    def forget(self, mask: np.ndarray) -> None:
        """Drop the plans of envs ``mask`` [N] (put into another state mid-episode): planned afresh next."""
        self.search.reset(self.env.num_envs, np.asarray(mask, dtype=bool))
