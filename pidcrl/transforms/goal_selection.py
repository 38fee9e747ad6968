"""TorchRL transforms that choose the next curriculum goal among Palette's candidates (paper IV-D).

Each selector reads ``candidate_goals`` ``[..., k, 2]`` and ``candidate_valid`` ``[..., k]`` and
writes ``curriculum_goal`` ``[..., 2]``, ``selection_fallback`` ``[...]`` (no valid candidate:
the previous curriculum goal, read from ``fallback_key``, is kept) and, for the score-based
selectors, ``selection_probs`` ``[..., k]``. Invalid candidates are never chosen (probability 0).
``fallbacks`` counts the fallbacks since construction.

Selectors (shared reference section 5):

* :class:`AverageSelection` - the mean of the valid candidates (optionally moved out of a wall).
* :class:`AIMSelection` - ``softmax(-f(s0, g) / temperature)``: ``f`` is the AIM potential
  (high near the goal, so ``-f(s0, g)`` is AIM's estimate of the temporal distance from the
  start state ``s0`` to ``g``): goals that AIM judges farther from the start are preferred. The
  potential normalises its inputs itself, exactly as it did in training.
* :class:`QSelection` - ``softmax(Q(g) / temperature)``: ``Q(g)`` is the twin-Q mean averaged
  over the last episode's observations and actions with ``g`` substituted as the goal: goals the
  agent already values (reachable from where it went) are preferred. On a stream of env steps,
  where a step holds no episode (``episode_key=None``), ``Q(g)`` is the agent's value of ``g`` from
  the step's observation, ``Q(o, g, pi(o, g))`` (:func:`policy_value`).
* :class:`AIMQSelection` - ``softmax((w_q Q(g) - w_aim f(s0, g)) / temperature)``, reference
  weights ``w_q = 10``, ``w_aim = 1``.
* :class:`MazeProgressSelection` - not the paper's: ``softmax(c(g) / temperature)``, ``c(g)`` the
  cell steps ``g`` lies along the maze's shortest path from the start towards the final goal
  (:meth:`~pidcrl.mazes.MazeSpec.path_progress`). It reads the maze map and the final goal, which
  the paper's selectors do not (as graph-based HGG variants read a map), so it is an oracle: it
  shows what choosing the candidate farthest along the maze does, for a comparison with the
  learned selectors.

* :class:`NoveltySelection` - not the paper's: ``softmax(d(g) / temperature)``, ``d(g)`` the
  distance in pixels from ``g`` to the nearest pixel of the episode's heatmap: goals beyond where
  the agent went are preferred. It reads only the heatmap (no map, no final goal, no network).

A new selector is one subclass of :class:`ScoreSelection` with a ``scores`` method (and a
``from_networks`` constructor if it needs the agent), registered with :func:`register_selector`.
"""

from __future__ import annotations

import abc
import inspect
import weakref
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from pidcrl.geometry import PixelGeometry
from pidcrl.image import distance_to_drawing
from pidcrl.mazes import MazeSpec, get_maze
from pidcrl.objectives import FastActor

__all__ = ["GoalSelection", "ScoreSelection", "AverageSelection", "AIMSelection", "QSelection", "AIMQSelection",
           "MazeProgressSelection", "NoveltySelection",
           "SELECTORS", "register_selector", "make_selector", "twin_q", "twin_q_over_trajectory", "deterministic_action",
           "policy_value"]


class GoalSelection(Transform, abc.ABC):
    """Base class: valid candidates -> one goal per heatmap, with the fallback.

    Args:
        in_keys: (candidate goals ``[..., k, 2]``, candidate validity ``[..., k]``).
        out_key: the chosen goal ``[..., 2]``.
        fallback_key: the goal used when no candidate is valid (the episode's own curriculum goal).
        fallback_flag_key: bool ``[...]``, ``True`` where the fallback was used.
        seed: seed of the selector's generator (softmax sampling).
    """

    def __init__(
        self,
        *,
        in_keys: tuple[NestedKey, NestedKey] = ("candidate_goals", "candidate_valid"),
        out_key: NestedKey = "curriculum_goal",
        fallback_key: NestedKey = "desired_goal",
        fallback_flag_key: NestedKey = "selection_fallback",
        seed: int | None = None,
    ):
        super().__init__(in_keys=list(in_keys), out_keys=[out_key, fallback_flag_key])
        self.fallback_key = fallback_key
        self.fallbacks = 0
        self.seed = torch.Generator().seed() if seed is None else int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    #: where the selection probabilities ``[..., k]`` are written (``None``: a selector without them)
    probs_key: NestedKey | None = None

    @abc.abstractmethod
    def choose(self, tensordict: TensorDictBase, goals: Tensor, valid: Tensor) -> tuple[Tensor, Tensor | None]:
        """Goals ``[B, 2]`` and selection probabilities ``[B, k]`` (or ``None``) from candidates
        ``[B, k, 2]`` of which ``valid`` ``[B, k]`` (each row has at least one valid candidate);
        ``tensordict`` is flattened to ``[B]``."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        goals = tensordict.get(self.in_keys[0])
        valid = tensordict.get(self.in_keys[1]).to(torch.bool) & torch.isfinite(goals).all(-1)
        batch = valid.shape[:-1]
        flat = tensordict.reshape(-1) if tensordict.batch_dims else tensordict.unsqueeze(0)
        g, v = goals.reshape(-1, *goals.shape[-2:]), valid.reshape(-1, valid.shape[-1])
        has = v.any(-1)
        fallback = flat.get(self.fallback_key).reshape(-1, 2).to(g.dtype)
        chosen, probs = fallback.clone(), torch.zeros(v.shape)
        if has.any():
            # rows without a valid candidate get a dummy one so that every selector sees >= 1 valid
            v_safe = v | ~has[:, None]
            g_safe = torch.where(v_safe[..., None] & v[..., None], g, fallback[:, None])
            picked, p = self.choose(flat, g_safe.nan_to_num(0.0), v_safe)
            chosen = torch.where(has[:, None], picked, fallback)
            if p is not None:
                probs = torch.where(has[:, None], p, 0.0)
        self.fallbacks += int((~has).sum())
        tensordict.set(self.out_keys[0], chosen.reshape(*batch, 2))
        tensordict.set(self.out_keys[1], (~has).reshape(batch))
        if self.probs_key is not None:
            tensordict.set(self.probs_key, probs.reshape(valid.shape))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        src = observation_spec[self.in_keys[1]]
        batch, dev = src.shape[:-1], src.device
        observation_spec[self.out_keys[0]] = Unbounded(shape=(*batch, 2), dtype=torch.float32, device=dev)
        observation_spec[self.out_keys[1]] = Binary(shape=batch, dtype=torch.bool, device=dev)
        if self.probs_key is not None:
            observation_spec[self.probs_key] = Unbounded(shape=src.shape, dtype=torch.float32, device=dev)
        return observation_spec


class AverageSelection(GoalSelection):
    """The mean of the valid candidates (deterministic).

    The mean of valid candidates on either side of a wall can lie inside it (on the U maze, one
    candidate in each corridor: the mean is in the wall between them). With ``project_to_free``
    a mean outside free space moves to the nearest point the agent's centre can reach
    (:meth:`~pidcrl.mazes.MazeSpec.nearest_free` with the agent radius as margin).

    Args:
        spec: the maze (needed by ``project_to_free``).
        project_to_free: move a mean that is not in free space to the nearest reachable point.
        **kwargs: see :class:`GoalSelection`.
    """

    def __init__(self, *, spec: MazeSpec | str | None = None, project_to_free: bool = False, **kwargs):
        if project_to_free and spec is None:
            raise ValueError("AverageSelection(project_to_free=True) needs the maze: pass spec=")
        super().__init__(**kwargs)
        self.spec = None if spec is None else get_maze(spec)
        self.project_to_free = bool(project_to_free)

    def choose(self, tensordict, goals, valid):
        w = valid.to(goals.dtype)[..., None]
        mean = (goals * w).sum(-2) / w.sum(-2)
        if self.project_to_free:
            mean = self.to_free(mean)
        return mean, None

    def to_free(self, goals: Tensor) -> Tensor:
        """``goals`` ``[B, 2]``, those outside free space moved to the nearest reachable point."""
        g = goals.detach().cpu().double().numpy()
        out = np.where(self.spec.is_free(g)[:, None], g, self.spec.nearest_free(g, margin=self.spec.agent_radius))
        return torch.as_tensor(out, dtype=goals.dtype, device=goals.device)


class ScoreSelection(GoalSelection):
    """Samples a candidate from ``softmax(scores / temperature)`` over the valid ones (``temperature=0``:
    the best-scoring one). Writes the probabilities to ``probs_key``.

    Args:
        temperature: softmax temperature (> 0), or 0 for the arg-max.
        probs_key: where the selection probabilities ``[..., k]`` are written.
        **kwargs: see :class:`GoalSelection`.
    """

    def __init__(self, *, temperature: float = 1.0, probs_key: NestedKey = "selection_probs", **kwargs):
        if not temperature >= 0:
            raise ValueError(f"temperature must be >= 0, got {temperature!r}")
        super().__init__(**kwargs)
        self.probs_key = probs_key
        self.out_keys = self.out_keys + [probs_key]
        self.temperature = float(temperature)

    @abc.abstractmethod
    def scores(self, tensordict: TensorDictBase, goals: Tensor) -> Tensor:
        """Scores ``[B, k]`` of candidates ``[B, k, 2]`` (higher = preferred)."""

    def choose(self, tensordict, goals, valid):
        s = self.scores(tensordict, goals).to(torch.float32)
        s = torch.where(valid, s, -torch.inf)
        if self.temperature == 0:
            probs = torch.nn.functional.one_hot(s.argmax(-1), s.shape[-1]).to(torch.float32)
        else:
            probs = torch.softmax(s / self.temperature, dim=-1)
        probs = torch.where(valid, probs, 0.0)
        idx = torch.multinomial(probs, 1, generator=self.generator)[:, 0]
        return goals[torch.arange(goals.shape[0]), idx], probs


def _aim_scores(aim_loss, start: Tensor, goals: Tensor) -> Tensor:
    """``f(s0, g)`` ``[B, k]`` for starts ``[B, 2]`` and candidates ``[B, k, 2]``."""
    dev = _device_of(aim_loss, goals.device)  # the network's device; the scores come back
    s0 = start[:, None].expand_as(goals).to(device=dev, dtype=goals.dtype)
    with torch.no_grad():
        return aim_loss.potential(s0, goals.to(dev))[..., 0].to(goals.device)


def _device_of(module, default: torch.device) -> torch.device:
    """Where a network (module) lives: its first parameter's device; ``default`` without any."""
    parameters = getattr(module, "parameters", None)
    for p in parameters() if callable(parameters) else ():
        return p.device
    return default


def twin_q(sac_loss, observation: Tensor, goal: Tensor, action: Tensor) -> Tensor:
    """Mean over the twin Q-networks of torchrl's ``SACLoss`` of ``Q(o, g, a)``: observations
    ``[..., d_o]``, goals ``[..., 2]`` and actions ``[..., d_a]`` of one batch shape -> ``[...]``
    (no gradient). The one place that calls the agent's critic outside its update: the inputs
    move to the critic's device (a GPU's) and the values come back to the observations'."""
    out, dev = observation.device, _device_of(sac_loss, observation.device)
    observation, goal, action = observation.to(dev), goal.to(device=dev, dtype=observation.dtype), action.to(dev)
    net = sac_loss.qvalue_network
    params = sac_loss.qvalue_network_params
    qs = []
    with torch.no_grad():
        for i in range(params.shape[0]):
            with params[i].to_module(net):
                qs.append(net.module(observation, goal, action))
    return torch.stack(qs).mean(0)[..., 0].to(out)


_FAST_ACTORS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # SACLoss -> FastActor, or None


def deterministic_action(sac_loss, observation: Tensor, goal: Tensor) -> Tensor:
    """The actor's deterministic action ``tanh(loc)`` for observations ``[..., d_o]`` and goals
    ``[..., 2]`` of one batch shape (the action evaluation takes; no gradient). Computed by
    :class:`~pidcrl.objectives.FastActor` (the same action on plain tensors, about 4x faster on
    a SAC batch) when it supports the actor, else by the torchrl actor. Computed on the actor's
    device; the actions come back to the observations'."""
    out, dev = observation.device, _device_of(sac_loss, observation.device)
    observation, goal = observation.to(dev), goal.to(dev)
    batch = observation.shape[:-1]
    td = TensorDict({"observation": observation.reshape(-1, observation.shape[-1]),
                     "desired_goal": goal.to(observation.dtype).reshape(-1, goal.shape[-1])}, [batch.numel()])
    if sac_loss not in _FAST_ACTORS:
        try:
            _FAST_ACTORS[sac_loss] = FastActor(sac_loss)
        except (ValueError, AttributeError, TypeError):  # an actor the fast path does not implement
            _FAST_ACTORS[sac_loss] = None
    fast = _FAST_ACTORS[sac_loss]
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        if fast is not None:
            action = fast(td).get("action")
        else:
            with sac_loss.actor_network_params.to_module(sac_loss.actor_network):
                action = sac_loss.actor_network(td).get("action")
    return action.reshape(*batch, -1).to(out)


def policy_value(sac_loss, observation: Tensor, goal: Tensor) -> Tensor:
    """``Q(o, pi(o, g), g)``, the twin-Q mean (:func:`twin_q`) at the actor's deterministic action
    (:func:`deterministic_action`): the agent's value of reaching ``g`` from ``o``. Observations
    ``[..., d_o]`` and goals ``[..., 2]`` of one batch shape -> ``[...]``."""
    return twin_q(sac_loss, observation, goal, deterministic_action(sac_loss, observation, goal))


def _q_scores(sac_loss, tensordict: TensorDictBase, goals: Tensor, *, episode_key: NestedKey | None,
              observation_key: NestedKey) -> Tensor:
    """``Q(g)`` ``[B, k]`` of the Q selectors: over the episode at ``episode_key``
    (:func:`twin_q_over_trajectory`), or with ``episode_key=None`` at the step's own observation
    (:func:`policy_value`)."""
    if episode_key is not None:
        return twin_q_over_trajectory(sac_loss, tensordict.get(episode_key), goals)
    B, k = goals.shape[:2]
    observation = tensordict.get(observation_key).reshape(B, -1)
    return policy_value(sac_loss, observation[:, None].expand(B, k, -1), goals)


def twin_q_over_trajectory(sac_loss, episode: TensorDictBase, goals: Tensor) -> Tensor:
    """Mean over the twin Q-networks and over the episode's steps of ``Q(o_t, g, a_t)`` for every
    candidate ``g``: ``episode`` ``[B, T]`` (``observation``, ``action``), ``goals`` ``[B, k, 2]`` -> ``[B, k]``."""
    B, k = goals.shape[:2]
    T = episode.shape[-1]
    obs = episode.get("observation")[:, None].expand(B, k, T, -1)
    act = episode.get("action")[:, None].expand(B, k, T, -1)
    g = goals[:, :, None].expand(B, k, T, 2)
    return twin_q(sac_loss, obs, g, act).mean(-1)


class AIMSelection(ScoreSelection):
    """``softmax(-f(s0, g) / temperature)`` (see the module docstring).

    Args:
        aim_loss: the :class:`~pidcrl.objectives.AIMLoss` (its current potential is used).
        start_key: the episode's start position ``[..., 2]``.
        **kwargs: see :class:`ScoreSelection`.
    """

    def __init__(self, aim_loss, *, start_key: NestedKey = "start", **kwargs):
        super().__init__(**kwargs)
        self.aim_loss = aim_loss
        self.start_key = start_key

    @classmethod
    def from_networks(cls, networks, **kwargs) -> "AIMSelection":
        return cls(networks.aim_loss, **kwargs)

    def scores(self, tensordict, goals):
        return -_aim_scores(self.aim_loss, tensordict.get(self.start_key).reshape(-1, 2), goals)


class QSelection(ScoreSelection):
    """``softmax(Q(g) / temperature)`` (see the module docstring).

    Args:
        sac_loss: torchrl's ``SACLoss`` (its current twin Q-networks are used).
        episode_key: the last episode ``[..., T]`` with ``observation`` and ``action``; ``None``
            to score each candidate at the step's own observation (a stream of env steps).
        observation_key: the observation read when ``episode_key`` is ``None``.
        **kwargs: see :class:`ScoreSelection`.
    """

    def __init__(self, sac_loss, *, episode_key: NestedKey | None = "episode",
                 observation_key: NestedKey = "observation", **kwargs):
        super().__init__(**kwargs)
        self.sac_loss = sac_loss
        self.episode_key, self.observation_key = episode_key, observation_key

    @classmethod
    def from_networks(cls, networks, **kwargs) -> "QSelection":
        return cls(networks.sac_loss, **kwargs)

    def scores(self, tensordict, goals):
        return _q_scores(self.sac_loss, tensordict, goals, episode_key=self.episode_key,
                         observation_key=self.observation_key)


class AIMQSelection(ScoreSelection):
    """``softmax((q_weight Q(g) - aim_weight f(s0, g)) / temperature)`` (see the module docstring).

    Args:
        sac_loss: torchrl's ``SACLoss`` (its current twin Q-networks are used).
        aim_loss: the :class:`~pidcrl.objectives.AIMLoss` (its current potential is used).
        q_weight, aim_weight: the weights of ``Q(g)`` and of the potential.
        start_key: the episode's start position ``[..., 2]`` (on a stream of env steps, for
            example, the agent's position ``achieved_goal``).
        episode_key, observation_key: where ``Q(g)`` is read, as in :class:`QSelection`.
        **kwargs: see :class:`ScoreSelection`.
    """

    def __init__(self, sac_loss, aim_loss, *, q_weight: float = 10.0, aim_weight: float = 1.0,
                 start_key: NestedKey = "start", episode_key: NestedKey | None = "episode",
                 observation_key: NestedKey = "observation", **kwargs):
        super().__init__(**kwargs)
        self.sac_loss, self.aim_loss = sac_loss, aim_loss
        self.q_weight, self.aim_weight = float(q_weight), float(aim_weight)
        self.start_key, self.episode_key, self.observation_key = start_key, episode_key, observation_key

    @classmethod
    def from_networks(cls, networks, **kwargs) -> "AIMQSelection":
        return cls(networks.sac_loss, networks.aim_loss, **kwargs)

    def scores(self, tensordict, goals):
        q = _q_scores(self.sac_loss, tensordict, goals, episode_key=self.episode_key,
                      observation_key=self.observation_key)
        f = _aim_scores(self.aim_loss, tensordict.get(self.start_key).reshape(-1, 2), goals)
        return self.q_weight * q - self.aim_weight * f


class MazeProgressSelection(ScoreSelection):
    """``softmax(c(g) / temperature)``, ``c(g)`` the cell steps of the maze's shortest path from
    the start towards the final goal that a candidate lies along (see the module docstring; an
    oracle that reads the maze map). One cell step of progress weighs ``e`` at temperature 1;
    temperature 0 takes the farthest candidate.

    Args:
        spec: the maze.
        **kwargs: see :class:`ScoreSelection`.
    """

    def __init__(self, *, spec: MazeSpec | str, **kwargs):
        super().__init__(**kwargs)
        self.spec = get_maze(spec)
        self._whole = float(self.spec.path_steps)

    def scores(self, tensordict, goals):
        progress = self.spec.path_progress(goals.detach().nan_to_num(0.0).cpu().double().numpy())  # NaN: a wall
        steps = torch.as_tensor(np.nan_to_num(progress * self._whole, nan=-1e9), dtype=torch.float32)
        return steps.to(goals.device)


class NoveltySelection(ScoreSelection):
    """``softmax(d(g) / temperature)``, ``d(g)`` the distance in pixels from candidate ``g`` to the
    nearest pixel the episode's heatmap drew (:func:`pidcrl.image.distance_to_drawing`): candidates
    beyond where the agent went are preferred. Not the paper's; it reads only the heatmap that
    Palette reads (no map, no final goal, no network), so it works wherever the inpainting does. On
    mazes whose start is at a dead end, as here, every free place the agent has not been is ahead
    of it. Temperature 0 takes the farthest candidate.

    Args:
        geometry: the heatmap's pixel geometry (the Palette model's).
        heatmap_key: the heatmap ``[..., 3, H, W]`` the candidates were inpainted from.
        **kwargs: see :class:`ScoreSelection`.
    """

    def __init__(self, *, geometry: PixelGeometry, heatmap_key: NestedKey = "heatmap", **kwargs):
        super().__init__(**kwargs)
        self.geometry = geometry
        self.heatmap_key = heatmap_key

    def scores(self, tensordict, goals):
        heat = tensordict.get(self.heatmap_key).reshape(goals.shape[0], 3, *self.geometry.shape)
        d = distance_to_drawing(heat, goals, self.geometry)
        return torch.where(torch.isfinite(d), d, 0.0)  # a blank heatmap: no preference


SELECTORS: dict[str, type[GoalSelection]] = {
    "average": AverageSelection,
    "aim": AIMSelection,
    "q": QSelection,
    "aim_q": AIMQSelection,
    "progress": MazeProgressSelection,
    "novelty": NoveltySelection,
}


def register_selector(name: str, cls: type[GoalSelection]) -> type[GoalSelection]:
    """Makes ``cls`` available to :func:`make_selector` (and to ``pidcrl.selector=name``)."""
    if not (isinstance(cls, type) and issubclass(cls, GoalSelection)):
        raise TypeError(f"a selector must be a GoalSelection subclass, got {cls!r}")
    SELECTORS[name] = cls
    return cls


def _init_parameters(cls) -> set[str]:
    """Keyword arguments a class (or a base it forwards ``**kwargs`` to) takes."""
    accepted = set()
    for klass in cls.__mro__:
        if "__init__" in vars(klass):
            accepted |= set(inspect.signature(klass.__init__).parameters)
    return accepted


def make_selector(name: str, networks: Any = None, **kwargs) -> GoalSelection:
    """The selector called ``name``, built from the agent's ``networks`` when it needs them.

    ``kwargs`` are the curriculum's selector settings: each selector takes those it knows
    (``temperature`` means nothing to averaging); a name no registered selector takes is refused.
    """
    if name not in SELECTORS:
        import difflib

        close = difflib.get_close_matches(name, list(SELECTORS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown goal selector {name!r}.{hint} Known: {', '.join(SELECTORS)}")
    cls = SELECTORS[name]
    known = set().union(*(_init_parameters(c) for c in SELECTORS.values())) | {"networks"}
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise TypeError(f"make_selector got {', '.join(map(repr, unknown))}, which no selector takes "
                        f"(known settings: {', '.join(sorted(known - {'self', 'args', 'kwargs'}))})")
    accepted = _init_parameters(cls)
    kwargs = {k: v for k, v in kwargs.items() if k in accepted}
    if hasattr(cls, "from_networks"):
        if networks is None:
            raise ValueError(f"selector {name!r} needs the agent's networks")
        return cls.from_networks(networks, **kwargs)
    return cls(**kwargs)
