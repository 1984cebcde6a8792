"""One-step lookahead on a point policy: a policy-improvement operator through the simulator.

At every control step, for each episode whose body is near the wall, ``candidates`` actions (the
base policy's own and ``candidates - 1`` perturbed ones) are flown ahead in copies of the env
(``GapVecEnv.copy_state_from``), each followed by the base policy to the end of the episode through
a ghost wall; the action whose flight scores best, pass + ``w_margin`` x clip(clearance / scale, -1, 1)
(the smallest clearance to the gap's edges, negative where it would have touched), is the one taken.
This is rollout-based policy improvement (Bertsekas): in a deterministic simulator the base action
is a candidate and wins ties, so the lookahead passes every episode the base policy passes whose
flight it does not change, and it changes a flight only for one that scores better.

It uses the simulator as a model, so it is a teacher for distillation and an upper reference for
what a point policy could fly, not something that ships.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_bridge.env import SUCCESS, EnvConfig, GapVecEnv
from sim_bridge.kernels import NO_SECTION


@dataclass
class LookaheadConfig:
    candidates: int = 32  # actions flown ahead per episode and step, the base policy's included
    sigma: float = 0.1  # std of the perturbations, normalised action units (the action is in [-1, 1])
    hold_steps: int = 1  # a candidate's offset is applied for this many steps, then the base policy flies
    near_m: float = 1.5  # search only while the centre is at most this far in front of the wall's centre plane
    horizon: int = 60  # control steps a copy flies ahead at most
    w_margin: float = 0.5
    margin_scale_m: float = 0.02
    max_copies: int = 16384  # copies flown at once (memory)
    label_tolerance: float = 0.1  # labels (act_and_label): candidates within this score of the best count as best
    seed: int = 0


def clearance_margin(clearance: np.ndarray, scale: float) -> np.ndarray:
    """clip(clearance / scale, -1, 1) per episode (``GapVecEnv.min_clearance``, m, through a ghost
    wall); -1 for an episode that never reached the wall (``NO_SECTION``)."""
    return np.where(clearance >= NO_SECTION, -1.0, np.clip(clearance / scale, -1.0, 1.0))


def on_active(act, obs: dict, env: GapVecEnv) -> np.ndarray:
    """``act(obs) -> actions [n, 4]`` evaluated on ``env``'s active rows only, zeros elsewhere: the
    copies a search flies end at different steps, and a frozen copy's action is never used (the
    policy's forward pass is most of a search's cost)."""
    live = np.flatnonzero(env._active)
    if len(live) == env.num_envs:
        return np.asarray(act(obs), dtype=np.float64)
    out = np.zeros((env.num_envs, 4))
    if len(live):
        out[live] = act({k: v[live] for k, v in obs.items()})
    return out


def ghost_copies(env: GapVecEnv, src: np.ndarray, env_config: EnvConfig) -> tuple[GapVecEnv, dict]:
    """Ghost-wall copies of ``env``'s envs ``src`` (one copy per entry; ``env_config`` with the wall
    made a ghost, no informed reset and ``env``'s episode length) and their observations: what a
    search flies ahead."""
    cfg = EnvConfig(**{**env_config.__dict__, "ghost_wall": True, "informed_reset_prob": 0.0,
                       "max_episode_steps": env.cfg.max_episode_steps})
    copies = GapVecEnv(len(src), env.gapset, config=cfg, params=env.params, autoreset=False)
    return copies, copies.copy_state_from(env, src)


def settle_episodes(env: GapVecEnv, term: np.ndarray, trunc: np.ndarray, info: dict, ok: np.ndarray,
                    done: np.ndarray) -> bool:
    """After a step: mark the episodes that just ended in ``done`` (their success in ``ok``, both
    updated in place) and freeze them; True once every episode has ended."""
    new = (term | trunc) & ~done
    if new.any():
        ok[new] = info["outcome"][new] == SUCCESS
        done |= new
        env.freeze(new)
    return bool(done.all())


def flight_scores(env: GapVecEnv, obs: dict, base, offsets: np.ndarray, hold: int, horizon: int,
                  w_margin: float, scale: float) -> np.ndarray:
    """Fly every copy in ``env`` (a ghost-wall env) with the base policy's action plus ``offsets``
    [N, 4] (clipped to [-1, 1]) for ``hold`` steps, then the base policy alone, until it ends or
    ``horizon`` steps; return each copy's score: pass (a success with clearance > 0) + w_margin x
    clip(clearance / scale, -1, 1), -w_margin for a copy that never reached the wall."""
    n = env.num_envs
    ok = np.zeros(n, dtype=bool)
    done = ~env._active.copy()
    for t in range(horizon):
        act = base(obs, env)
        if t < hold:
            act = np.clip(act + offsets, -1.0, 1.0)
        obs, _, term, trunc, info = env.step(act)
        if settle_episodes(env, term, trunc, info, ok, done):
            break
    c = env.min_clearance
    ok &= c > 0.0
    return ok + w_margin * clearance_margin(c, scale)


class LookaheadPolicy:
    """A base point policy (``base(obs, env) -> actions [N, 4]``, deterministic and stateless) with
    one-step lookahead near the wall; for :func:`training.evaluate.evaluate` and as a teacher.

    ``searched`` counts the (episode, step) pairs searched and ``changed`` those where a perturbed
    candidate won."""

    pixels = False

    def __init__(self, base, gapset, config: LookaheadConfig | None = None, env_config: EnvConfig | None = None):
        self.base = base
        self.gapset = gapset
        self.cfg = config or LookaheadConfig()
        if self.cfg.candidates < 1 or self.cfg.hold_steps < 1 or self.cfg.sigma < 0:
            raise ValueError("lookahead needs candidates >= 1, hold_steps >= 1 and sigma >= 0")
        self.env_config = env_config or EnvConfig()
        self.rng = np.random.default_rng(self.cfg.seed)
        self.searched = 0
        self.changed = 0

    def reset(self, n: int, mask=None) -> None:
        pass

    def __call__(self, obs: dict, env: GapVecEnv) -> np.ndarray:
        return self.act_and_label(obs, env)[0]

    def act_and_label(self, obs: dict, env: GapVecEnv) -> tuple[np.ndarray, np.ndarray]:
        """(the best candidate's action, a label for imitation) [N, 4] each. The label is the base
        action where it scores within ``label_tolerance`` of the best, else the base action plus the
        mean offset of the candidates that do: a random best offset is a noisy target, and the mean
        of several that all work is a central one."""
        act = np.asarray(self.base(obs, env), dtype=np.float64)
        label = act.copy()
        near = np.flatnonzero(env._active & (env.xg >= -self.cfg.near_m))
        K = self.cfg.candidates
        if K == 1 or len(near) == 0:
            return act, label
        per = max(1, self.cfg.max_copies // K)
        for s in range(0, len(near), per):
            idx = near[s:s + per]
            act[idx], label[idx] = self._search(obs, env, idx, act[idx])
        return act, label

    def _search(self, obs, env, idx, base_act):
        K, m = self.cfg.candidates, len(idx)
        copies, cobs = ghost_copies(env, np.repeat(idx, K), self.env_config)
        off = self.rng.normal(0.0, self.cfg.sigma, (m, K, 4))
        off[:, 0] = 0.0  # the base action itself, first: argmax keeps it on a tie
        score = flight_scores(copies, cobs, self.base, off.reshape(m * K, 4), self.cfg.hold_steps,
                              self.cfg.horizon, self.cfg.w_margin, self.cfg.margin_scale_m).reshape(m, K)
        best = score.argmax(axis=1)
        self.searched += m
        self.changed += int((best > 0).sum())
        top = score >= score.max(axis=1, keepdims=True) - self.cfg.label_tolerance
        mean_off = (off * top[..., None]).sum(1) / top.sum(1, keepdims=True)
        mean_off[top[:, 0]] = 0.0  # the base is among the best: keep it
        return (np.clip(base_act + off[np.arange(m), best], -1.0, 1.0),
                np.clip(base_act + mean_off, -1.0, 1.0))


class LookaheadTeacher:
    """A point teacher (``gaprt.policy.OnnxPolicy``: obs -> (action, command)) whose labels come from
    the lookahead around it on the env it labels (``training.distill --teacher-lookahead``): near the
    wall the label is the lookahead's (``LookaheadPolicy.act_and_label``), elsewhere its own action.
    ``path`` and ``meta`` are the teacher's, for the run's records."""

    def __init__(self, policy, env: GapVecEnv, config: LookaheadConfig | None = None):
        if env.cfg.noise.any:
            raise ValueError("a lookahead teacher needs an env without sensor noise or latency "
                             "(its copies of the env would not see what the student sees)")
        self.policy, self.env = policy, env
        self.path, self.meta = policy.path, policy.meta
        self.search = LookaheadPolicy(lambda obs, env: on_active(lambda o: policy(o)[0], obs, env),
                                      env.gapset, config)

    def __call__(self, obs: dict) -> tuple[np.ndarray, None]:
        return self.search.act_and_label(obs, self.env)[1].astype(np.float32), None
