"""CLiFF-LHMP rollouts as a NumPyro generative program (and CVM, the same program without a map).

One particle is one (person, sample) pair. At each of ``n_steps`` steps of Δt [s], :func:`cliff_program`:

1. finds the map locations whose squared distance to the current position is < ``radius_sq`` [m²] (the
   reference code compares the *squared* distance with r_s, i.e. ``radius_sq = r_s``; the default mode uses the
   true radius, ``radius_sq = r_s²``) through a :class:`~bayes_cliff.prediction.neighbours.GridIndex` (3×3 bins, padded
   candidate lists; never a particles × locations matrix);
2. if there is none, the rollout ends: ``alive`` turns False for good and the position stays frozen (never NaN);
3. picks one location (``select="ratio"``: the highest observation ratio, ties as the reference code breaks
   them; ``"nearest"``: the closest);
4. samples a component, site ``"component"`` (Categorical by weight), then (θ_s, ρ_s), site ``"velocity"``
   (MultivariateNormal of that component, θ wrapped into [0, 2π) afterwards, as the reference does);
5. blends the heading: Δ = wrapped |θ_s − θ| in [0, π], λ = exp(−β Δ²), new θ = circular mean of θ_s (weight
   λ) and θ (weight 1 − λ); speed per ``speed_rule`` (``"observed"``: unchanged, the reference);
6. records (position before moving, new heading, alive) and moves by speed · Δt along the new heading.

Both sites live in plate ``"particle"`` inside ``numpyro.contrib.control_flow.scan``, so a trace has
``component`` (T, N) and ``velocity`` (T, N, 2); ``handlers.condition`` / ``substitute`` on them work as usual.
Dead particles' sites are masked out of the log density (``handlers.mask``).

Posterior-predictive rollouts: with a posterior :class:`~bayes_cliff.maps.cliffmap.CliffMap` (leading draw axis of
size D) sample ``s`` of every person uses draw ``s mod D`` for the whole rollout (deterministic, spreads the
samples evenly over the draws); a point map is one draw.

Speed: the map is padded to recurring shapes (:func:`prepare_map`), so maps of similar size (a data-efficiency
sweep, posterior draws, other radii) reuse one compilation; gathers are 1-D and fenced by optimization barriers,
which XLA on CPU runs several times faster than row gathers it copies into every consumer.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro import handlers
from numpyro.contrib.control_flow import scan

from bayes_cliff.angles import TWO_PI, wrap_positive
from bayes_cliff.maps.cliffmap import CliffMap, repair_covariances
from bayes_cliff.prediction.neighbours import GridIndex, bucket

SELECT_RULES = ("ratio", "nearest")
#: largest pace factor of the default mode (a particle walks at most this much faster than observed)
PACE_MAX = 2.0
SPEED_RULES = ("observed", "sampled", "blend", "pull")


# ------------------------------------------------------------------------------------------------ map for rollouts
@dataclasses.dataclass(frozen=True)
class RolloutMap:
    """A CliffMap laid out for rollouts, padded to recurring shapes (maps of similar size share a compilation).

    Rows from ``L`` (= ``index.n_locations``) on are padding; row ``L`` is the sentinel "no location" (one unit
    component, never a neighbour).

    Attributes:
        centres: (L', 2) [m], L' ≥ L + 1. ratio: (L',) observation ratio.
        weights: (D, L', K); means: (D, L', K, 2) (θ [rad], ρ [m/s]); scale_tril: (D, L', K, 2, 2) lower
            Cholesky factors of the (θ, ρ) covariances.
        index: the neighbour index (cell ≥ √radius_sq).
        radius_sq: () neighbour threshold on the squared distance [m²].
        select: location rule, one of :data:`SELECT_RULES` (static).
    """

    centres: jax.Array
    ratio: jax.Array
    weights: jax.Array
    means: jax.Array
    scale_tril: jax.Array
    index: GridIndex
    radius_sq: jax.Array
    select: str

    @property
    def n_draws(self) -> int:
        return int(self.weights.shape[0])


jax.tree_util.register_dataclass(
    RolloutMap,
    data_fields=["centres", "ratio", "weights", "means", "scale_tril", "index", "radius_sq"],
    meta_fields=["select"],
)


def prepare_map(cmap: CliffMap, radius_sq: float, select: str = "ratio", *, pad: bool = True) -> RolloutMap:
    """Lay out ``cmap`` for rollouts with neighbours at squared distance < ``radius_sq`` [m²].

    ``pad``: locations rounded up to a power of two (at least 512) and the index table likewise
    (:meth:`GridIndex.build`), so that a sweep over maps compiles the rollout once per size class.
    """
    if select not in SELECT_RULES:
        raise ValueError(f"select must be one of {SELECT_RULES}, got {select!r}")
    if not (math.isfinite(radius_sq) and radius_sq > 0):
        raise ValueError(f"radius_sq must be a positive number of m², got {radius_sq}")
    # (D, L, K, ...); a point map: D = 1. Rollouts follow fitted flows: prior-only slots (CliffMap.prior_only) left out
    weights, means, covs, mask = (np.asarray(a) for a in cmap.fitted().mixture_draws())
    d, n_loc, k = weights.shape
    weights = np.where(mask, weights, 0.0).astype(np.float64)
    total = weights.sum(-1, keepdims=True)
    weights = np.where(total > 0, weights / np.where(total > 0, total, 1.0), np.eye(k)[0])
    covs = np.where(mask[..., None, None], np.asarray(covs, np.float64), np.eye(2))
    covs, _ = repair_covariances(covs, floor=1e-14)
    tril = np.linalg.cholesky(covs)
    rows = bucket(n_loc + 1, 512) if pad else n_loc + 1
    extra = rows - n_loc

    def grow(a, fill, axis=1):
        shape = list(a.shape)
        shape[axis] = extra
        return np.concatenate([a, np.broadcast_to(fill, shape)], axis=axis)

    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return RolloutMap(
        centres=f32(grow(np.asarray(cmap.centres, np.float64), 0.0, axis=0)),
        ratio=f32(grow(np.asarray(cmap.observation_ratio, np.float64), 0.0, axis=0)),
        weights=f32(grow(weights, np.eye(k)[0])),
        means=f32(grow(np.asarray(means, np.float64), 0.0)),
        scale_tril=f32(grow(tril, np.eye(2))),
        index=GridIndex.build(np.asarray(cmap.centres), math.sqrt(radius_sq), pad=pad),
        radius_sq=jnp.float32(radius_sq),
        select=select,
    )


def select_location(rmap: RolloutMap, xy: jax.Array):
    """Chosen location (N,) int32 (sentinel ``L`` when none) and ``found`` (N,) bool for positions (N, 2).

    ``"ratio"`` follows the reference loop exactly: the first neighbour (in location order) with the largest
    observation ratio; if that largest ratio is 0, the last neighbour (its ``not max_ratio`` test).
    """
    return pick_location(rmap, *rmap.index.query(rmap.centres, xy, rmap.radius_sq))


def pick_location(rmap: RolloutMap, cand, valid, d2):
    """:func:`select_location` from a neighbour query's ``(cand, valid, d2)`` (..., M) (so that a query made for
    another purpose, e.g. checking a candidate step, is not repeated): (location (...,), found (...,))."""
    found = valid.any(-1)
    m = cand.shape[-1]
    slot = jnp.arange(m)
    if rmap.select == "nearest":
        j = jnp.argmin(jnp.where(valid, d2, jnp.inf), axis=-1)
    else:
        r = jnp.where(valid, rmap.ratio[jnp.minimum(cand, rmap.ratio.shape[0] - 1)], -jnp.inf)
        r = jax.lax.optimization_barrier(r)  # one gather, not one per consumer
        top = r.max(-1)
        first_max = jnp.argmax(r, axis=-1)
        last_valid = jnp.max(jnp.where(valid, slot, -1), axis=-1)
        j = jnp.where(top > 0, first_max, last_valid)
    # one-hot pick instead of take_along_axis (a slow gather on CPU)
    loc = jnp.sum(jnp.where(slot == j[..., None], cand, 0), axis=-1)
    return jnp.where(found, loc, rmap.index.n_locations), found


def blend_heading(theta, theta_s, beta, rate=None):
    """Circular mean of θ_s (weight λ) and θ (weight 1 − λ), λ = exp(−β Δ²); returns (new θ in [0, 2π), λ).
    ``rate`` (the default mode): λ becomes 1 − (1 − λ)^rate, the share that acts in a step of rate × the time
    the blend was defined for (rate = Δt / ``blend_s``), so the pull toward the map per second does not grow with
    the number of steps per second; None (the reference): the published per-step λ.

    Written as θ rotated by ``atan2(λ sin d, (1 − λ) + λ cos d)``, d = θ_s − θ, which is the same circular
    mean but gives exactly θ when λ = 0 (β → ∞: CVM).
    """
    d = theta_s - theta
    delta = jnp.abs(jnp.arctan2(jnp.sin(d), jnp.cos(d)))
    d2 = delta * delta
    lam = jnp.where(d2 > 0, jnp.exp(-beta * jnp.where(d2 > 0, d2, 1.0)), 1.0)
    if rate is not None:
        lam = 1.0 - jnp.maximum(1.0 - lam, 0.0) ** rate
    rot = jnp.arctan2(lam * jnp.sin(d), (1.0 - lam) + lam * jnp.cos(d))
    out = wrap_positive(theta + rot)
    return jnp.where((out >= TWO_PI) | (out <= 0), 0.0, out), lam


# ------------------------------------------------------------------------------------------------ the default step
@dataclasses.dataclass(frozen=True)
class Lasting:
    """Parameters of the default mode's step (:func:`lasting_step`).

    Attributes:
        speed_pull: () share of the way the speed moves toward the sampled map speed ρ_s each step (0: the
            observed speed kept, 1: ρ_s).
        heading_sd: () [rad/√s] standard deviation of a Gaussian turn added to the blended heading each step
            (site ``"turn"``), scaled by √Δt.
        pace_sd: () spread of each particle's pace: its start speed is multiplied once by
            clip(pace_mean + pace_sd · z, 0, :data:`PACE_MAX`), z ~ N(0, 1) (site ``"pace"``): people keep their
            own, uncertain, speed.
        pace_mean: () mean of that pace factor: a speed-bias correction (the people's future path speed over
            their observed speed; 1: none).
        speed_sd: () [m/s/√s] standard deviation of a Gaussian change of speed each step (site ``"accel"``), scaled
            by √Δt; the speed is floored at 0 (a person may slow down to a stop and walk on).
        component: ``"weight"`` (the reference: Categorical by weight) or ``"responsibility"`` (the posterior
            responsibility of each component given the particle's current velocity: weight × density) (static).
        search_sd: () [rad] extra turn of the later tries: try r (0-based) of R adds a turn of standard deviation
            search_sd · r / (R − 1) (drawn with the turn noise as one Gaussian, site ``"turn"``), so that a
            particle facing the map's edge looks around it before it gives up (try 0 is the plain draw).
        resp_temp: () temperature of the responsibilities (≥ 1 flattens them toward the weights; 1: the
            posterior responsibility, ∞: by weight): the log density of the particle's velocity is divided by it, so
            that where the flow branches more particles take the other branch.
        blend_rate: () Δt / ``blend_s``: the heading blend's λ acts as 1 − (1 − λ)^blend_rate per step
            (:func:`blend_heading`; 1: the published per-step blend, as tuned on ATC's 1 s step).
        memory: () AR(1) coefficient per step of the particle's standardised deviation from its component (z in
            :func:`lasting_step`; start z ~ N(0, I), site ``"z0"``), in [0, 1): exp(−Δt / τ) for a memory time τ.
        tries: velocities drawn per particle and step (plate ``"try"``); the first whose next position still has a
            map location within r_s is taken (static, ≥ 1).
        resample: a particle none of whose tries stays on the map takes the state of a random particle of the same
            person that stays (site ``"ancestor"``: sequential Monte Carlo resampling from the survivors) (static).
        keep_speed: a resampled particle takes its sibling's position, heading and deviation but keeps its own
            speed (its pace), so that resampling does not collapse the spread of paces along the track (static).
        follow_share, follow_beta: () the last round(follow_share · samples) samples of every person are map
            followers: they blend their heading with sharpness ``follow_beta`` instead of β (0: the map's heading
            taken whole) and are resampled from the followers (:func:`particle_beta`, :func:`_ancestors`).
        followers: whether there are followers at all (static; False: follow_share and follow_beta unread, and
            the step compiles without them).
    """

    speed_pull: jax.Array
    heading_sd: jax.Array
    speed_sd: jax.Array
    pace_sd: jax.Array
    search_sd: jax.Array = 0.0
    memory: jax.Array = 0.0
    resp_temp: jax.Array = 1.0
    blend_rate: jax.Array = 1.0
    pace_mean: jax.Array = 1.0
    follow_share: jax.Array = 0.0
    follow_beta: jax.Array = 0.0
    component: str = "responsibility"
    tries: int = 4
    resample: bool = True
    keep_speed: bool = False
    followers: bool = False


jax.tree_util.register_dataclass(Lasting, data_fields=["speed_pull", "heading_sd", "speed_sd", "pace_sd",
                                                                  "search_sd", "memory", "resp_temp", "blend_rate",
                                                                  "pace_mean",
                                                                  "follow_share", "follow_beta"],
                                 meta_fields=["component", "tries", "resample", "keep_speed", "followers"])


def _responsibility_logits(rmap: RolloutMap, row, heading, speed, temp=1.0):
    """(N, K) log weight + log density / ``temp`` of the particle's velocity (θ, ρ) under each component (θ difference
    wrapped into [−π, π)); padded components have weight 0 (−inf)."""
    k = rmap.weights.shape[-1]
    w = _rows(rmap.weights, row)
    flat = row[:, None] * k + jnp.arange(k)
    mt, mr = (rmap.means[..., i].reshape(-1)[flat] for i in range(2))
    tril = rmap.scale_tril.reshape(-1, 4)
    a, b, c = (tril[:, i][flat] for i in (0, 2, 3))
    d1 = jnp.arctan2(jnp.sin(heading[:, None] - mt), jnp.cos(heading[:, None] - mt))
    d2 = speed[:, None] - mr
    z1 = d1 / a
    z2 = (d2 - b * z1) / c
    loglik = -0.5 * (z1 * z1 + z2 * z2) - jnp.log(a) - jnp.log(c)
    logw = jnp.where(w > 0, jnp.log(jnp.where(w > 0, w, 1.0)), -jnp.inf)
    out = logw + loglik / temp
    return jnp.where(jnp.isfinite(out).any(-1, keepdims=True), out, logw)


class InverseCdfCategorical(dist.CategoricalLogits):
    """A Categorical (by logits) sampled by the inverse CDF: one uniform per draw instead of the Gumbel-max trick's
    K (the same distribution, a third of the random numbers for K = 3, a twentieth for 20 siblings); a category of
    probability 0 is never drawn (u ∈ (0, total])."""

    def sample(self, key, sample_shape=()):
        shape = sample_shape + self.batch_shape
        c = jnp.cumsum(jax.nn.softmax(self.logits, -1), -1)
        u = (1.0 - jax.random.uniform(key, shape + (1,))) * c[..., -1:]
        return (jnp.broadcast_to(c, shape + c.shape[-1:]) < u).sum(-1).astype(jnp.int32)


def _ancestors(stays, samples: int, stratum=None):
    """Site ``"ancestor"``: for each particle, a random particle of the same person (groups of ``samples``) among
    those that ``stay``; returns (flat index (N,), whether the person had a survivor (N,)).

    ``stratum`` (N,) int (optional): a particle draws only from the survivors of its own stratum (the map followers
    from the followers, :func:`particle_beta`), and from every survivor of its person when its stratum has none."""
    n = stays.shape[0]
    g = stays.reshape(-1, samples)
    has = g.any(-1, keepdims=True)
    ok = jnp.broadcast_to(g[:, None, :], (g.shape[0], samples, samples))
    if stratum is not None:
        st = stratum.reshape(-1, samples)
        own = ok & (st[:, :, None] == st[:, None, :])
        ok = jnp.where(own.any(-1, keepdims=True), own, ok)
    logits = jnp.where(ok, 0.0, -jnp.inf)
    logits = jnp.where(has[:, :, None], logits, 0.0)
    j = numpyro.sample("ancestor", InverseCdfCategorical(logits=logits.reshape(n, samples)))
    base = (jnp.arange(n) // samples) * samples
    return base + j, jnp.repeat(has[:, 0], samples)


def followers_of(par: Lasting, n: int, samples: int):
    """(N,) bool: the map followers, the last round(``follow_share`` · samples) samples of every person
    (stratified: the same count for everyone)."""
    return jnp.arange(n) % samples >= samples - jnp.round(par.follow_share * samples)


def particle_beta(par: Lasting, beta, n: int, samples: int):
    """(N,) heading-blend sharpness of each particle [1/rad²]: ``follow_beta`` for the map followers
    (:func:`followers_of`), ``beta`` for the others."""
    return jnp.where(followers_of(par, n, samples), par.follow_beta, beta)


def lasting_step(rmap: RolloutMap, par: Lasting, carry, draw, *, dt, beta, samples: int):
    """One step of the default mode (the scan body of :func:`cliff_program`).

    Location as the mode selects; ``par.tries`` candidate (component, velocity) draws per particle (sites
    ``"component"``, ``"velocity"``, ``"turn"``, ``"accel"`` in plates ``"try"`` × ``"particle"``).
    A candidate velocity is the component's mean plus its Cholesky factor times the particle's standardised
    deviation z, an AR(1) with coefficient ``par.memory`` (z' = a z + √(1 − a²) ε, ε the ``"velocity"`` site): a
    particle keeps walking on its side of the flow for a while, so the cloud spreads with the map's own spread
    (a = 0: a fresh draw every step, as the reference). The heading is blended as the reference does
    (λ = exp(−β Δ²)) plus a turn, the speed pulled toward ρ_s; the first candidate whose next position keeps a map
    location within r_s is taken. A particle with none takes a surviving sibling's state (``par.resample``), else
    waits one step where it is (its position is on the map), turned and with the speed of its first candidate,
    and draws again at the next step: a default-mode rollout stops only if it starts off the map.

    Speed (issue 14): the carry holds the location of the current position, taken from the chosen try's
    neighbour query (no second query per step); the Categorical sites are sampled by the inverse CDF
    (:class:`InverseCdfCategorical`: one uniform per draw, not K Gumbels, and one instead of ``samples`` for the
    ancestor) and the turn and search noise are one Gaussian: half the random numbers of the first version, the
    same distribution (a different stream for a given key; tests/prediction/test_rollout.py checks it against
    the loop twin and the sampler against the Categorical).
    """
    pos, last, heading, speed, alive, z, loc, found = carry
    n = pos.shape[0]
    with numpyro.plate("particle", n):
        alive_now = alive & found  # loc, found: the location of pos, from the previous step's query of the tries
        row = draw * rmap.weights.shape[1] + loc
        if par.component == "responsibility":
            logits = _responsibility_logits(rmap, row, heading, speed, par.resp_temp)
        else:
            w = _rows(rmap.weights, row)
            logits = jnp.where(w > 0, jnp.log(jnp.where(w > 0, w, 1.0)), -jnp.inf)
        with handlers.mask(mask=alive_now), numpyro.plate("try", par.tries, dim=-2):
            comp = numpyro.sample("component", InverseCdfCategorical(logits=logits))
            mean, tril = _component(rmap, jnp.broadcast_to(row, comp.shape), comp)
            eps = numpyro.sample("velocity", dist.Normal(0.0, 1.0).expand([2]).to_event(1))
            # the turn noise (heading_sd √Δt) and try r's search turn (search_sd r / (R − 1)): one Gaussian
            widen = (jnp.arange(par.tries, dtype=jnp.float32) / max(par.tries - 1, 1))[:, None]
            turn_sd = jnp.sqrt(par.heading_sd**2 * dt + (par.search_sd * widen) ** 2)
            turn = numpyro.sample("turn", dist.Normal(0.0, 1.0)) * turn_sd
            accel = numpyro.sample("accel", dist.Normal(0.0, 1.0)) * par.speed_sd * jnp.sqrt(dt)
        cand_z = par.memory * z + jnp.sqrt(1.0 - par.memory**2) * eps  # (R, N, 2)
        v = mean + jnp.einsum("...ij,...j->...i", tril, cand_z)
        beta_p = particle_beta(par, beta, n, samples) if par.followers else beta
        blended, _ = blend_heading(heading, wrap_positive(v[..., 0]), beta_p, par.blend_rate)
        cand_heading = wrap_positive(blended + turn)
        cand_heading = jnp.where((cand_heading >= TWO_PI) | (cand_heading <= 0), 0.0, cand_heading)
        cand_speed = jnp.maximum(speed + par.speed_pull * (jnp.maximum(v[..., 1], 0.0) - speed) + accel, 0.0)
        step_xy = cand_speed[..., None] * jnp.stack([jnp.cos(cand_heading), jnp.sin(cand_heading)], -1) * dt
        cand_next = pos + step_xy  # (R, N, 2)
        cand, valid, d2 = rmap.index.query(rmap.centres, cand_next, rmap.radius_sq)  # (R, N, M)
        ok = valid.any(-1)  # (R, N)
        first = jnp.argmax(ok, axis=0)
        chosen = jnp.arange(par.tries)[:, None] == first[None, :]
        pick = chosen.astype(cand_speed.dtype)
        # the next position's location from the chosen try's query (the next step does not query again)
        new_loc, _ = pick_location(rmap, jnp.where(chosen[..., None], cand, 0).sum(0),
                                   (chosen[..., None] & valid).any(0), jnp.where(chosen[..., None], d2, 0.0).sum(0))
        nxt = (pick[..., None] * cand_next).sum(0)
        new_heading = (pick * cand_heading).sum(0)  # an exact pick (one-hot), no circular averaging
        new_speed = (pick * cand_speed).sum(0)
        new_z = (pick[..., None] * cand_z).sum(0)
        stays = alive_now & ok.any(0)
        if par.resample:
            anc, has = _ancestors(stays, samples, followers_of(par, n, samples) if par.followers else None)
            take = alive_now & ~stays & has
            nxt = jnp.where(take[:, None], nxt[anc], nxt)
            new_heading = jnp.where(take, new_heading[anc], new_heading)
            if not par.keep_speed:
                new_speed = jnp.where(take, new_speed[anc], new_speed)
            new_z = jnp.where(take[:, None], new_z[anc], new_z)
            new_loc = jnp.where(take, new_loc[anc], new_loc)
            stays = stays | take
        # no candidate stays on the map (and no sibling to copy): wait where it is (on the map) this step
        nxt = jnp.where((alive_now & ~stays)[:, None], pos, nxt)
        new_loc = jnp.where(alive_now & ~stays, loc, new_loc)
    new_heading = jnp.where(alive_now, new_heading, heading)
    new_speed = jnp.where(alive_now, new_speed, speed)
    new_z = jnp.where(alive_now[:, None], new_z, z)
    rec = jnp.where(alive_now[:, None], pos, last)
    nxt = jnp.where(alive_now[:, None], nxt, pos)
    new_loc = jnp.where(alive_now, new_loc, loc)
    return (nxt, rec, new_heading, new_speed, alive_now, new_z, new_loc, alive_now), (rec, new_heading, alive_now)


# ------------------------------------------------------------------------------------------------ the program
def _rows(a, row):
    """``a`` (D, L', K) at flat (draw, location) rows (N,) -> (N, K), by 1-D gathers (fast on CPU)."""
    k = a.shape[-1]
    return jax.lax.optimization_barrier(a.reshape(-1)[row[:, None] * k + jnp.arange(k)])


def _component(rmap: RolloutMap, row, comp):
    """Mean (N, 2) and Cholesky factor (N, 2, 2) of component ``comp`` at flat rows ``row``, by 1-D gathers."""
    k = rmap.weights.shape[-1]
    flat = row * k + comp
    mean = jnp.stack([rmap.means[..., i].reshape(-1)[flat] for i in range(2)], -1)
    tril = rmap.scale_tril.reshape(-1, 4)
    l00, l10, l11 = (tril[:, i][flat] for i in (0, 2, 3))
    zero = jnp.zeros_like(l00)
    tril = jnp.stack([jnp.stack([l00, zero], -1), jnp.stack([l10, l11], -1)], -2)
    return jax.lax.optimization_barrier((mean, tril))


def cliff_program(xy0, speed0, heading0, draw, rmap: RolloutMap | None, *, n_steps: int, dt, beta,
                  speed_rule: str = "observed", lasting: Lasting | None = None, samples: int = 1):
    """The generative program for N particles; ``rmap=None`` gives CVM (no sites). ``lasting``: the default
    mode's step (:func:`lasting_step`; particles are person-major groups of ``samples``), else the reference's.

    Args:
        xy0: (N, 2) start positions [m]; speed0: (N,) [m/s]; heading0: (N,) [rad]; draw: (N,) int32 posterior
            draw of each particle (0 for a point map).
        n_steps: recorded states per rollout (static); dt: step [s]; beta: heading-blend sharpness [1/rad²].

    Returns ``(xy (T, N, 2) [m], heading (T, N) [rad], alive (T, N) bool)``; state 0 is the start position.
    """
    n = xy0.shape[0]
    heading0 = wrap_positive(heading0)
    # float32 mod of a tiny negative angle rounds up to 2π, and of a negative denormal returns it (XLA compares
    # denormals as 0, so "< 0" misses it; "<= 0" catches it and leaves 0 as it is)
    heading0 = jnp.where((heading0 >= TWO_PI) | (heading0 <= 0), 0.0, heading0)

    def step(carry, _):
        if rmap is not None and lasting is not None:
            return lasting_step(rmap, lasting, carry, draw, dt=dt, beta=beta, samples=samples)
        pos, last, heading, speed, alive = carry
        if rmap is None:
            alive_now, new_heading, new_speed = alive, heading, speed
        else:
            with numpyro.plate("particle", n):
                loc, found = select_location(rmap, pos)
                alive_now = alive & found
                row = draw * rmap.weights.shape[1] + loc  # flat (draw, location) row
                with handlers.mask(mask=alive_now):
                    comp = numpyro.sample("component", dist.Categorical(probs=_rows(rmap.weights, row)))
                    mean, tril = _component(rmap, row, comp)
                    v = numpyro.sample("velocity", dist.MultivariateNormal(mean, scale_tril=tril))
            theta_s = wrap_positive(v[:, 0])
            blended, lam = blend_heading(heading, theta_s, beta)
            new_heading = jnp.where(alive_now, blended, heading)
            if speed_rule == "sampled":
                rho = jnp.maximum(v[:, 1], 0.0)
            elif speed_rule == "blend":
                rho = lam * jnp.maximum(v[:, 1], 0.0) + (1.0 - lam) * speed
            else:
                rho = speed
            new_speed = jnp.where(alive_now, rho, speed)
        rec = jnp.where(alive_now[:, None], pos, last)
        move = new_speed[:, None] * jnp.stack([jnp.cos(new_heading), jnp.sin(new_heading)], -1) * dt
        nxt = jnp.where(alive_now[:, None], pos + move, pos)
        return (nxt, rec, new_heading, new_speed, alive_now), (rec, new_heading, alive_now)

    if rmap is not None and lasting is not None:
        with numpyro.plate("particle", n):
            z = numpyro.sample("pace", dist.Normal(0.0, 1.0))
            z0 = numpyro.sample("z0", dist.Normal(0.0, 1.0).expand([2]).to_event(1))
        speed0 = speed0 * jnp.clip(lasting.pace_mean + lasting.pace_sd * z, 0.0, PACE_MAX)
    init = (xy0, xy0, heading0, speed0, jnp.ones(n, bool))
    if rmap is not None and lasting is not None:
        init = init + (z0, *select_location(rmap, xy0))
    _, (xy, heading, alive) = scan(step, init, None, length=n_steps)
    numpyro.deterministic("xy", xy)
    numpyro.deterministic("alive", alive)
    return xy, heading, alive


@functools.partial(jax.jit, static_argnames=("n_steps", "samples", "speed_rule"))
def rollout(key, xy0, speed0, heading0, rmap: RolloutMap | None, *, n_steps: int, samples: int, dt, beta,
            speed_rule: str = "observed", lasting: Lasting | None = None):
    """Batched rollouts of P people × ``samples`` in one jitted call.

    Args:
        key: ``jax.random`` key; xy0 (P, 2) [m], speed0 (P,) [m/s], heading0 (P,) [rad]: start states.
        rmap: :func:`prepare_map` output, or ``None`` for CVM.
        lasting: the default mode's parameters (:class:`Lasting`), or ``None`` for the reference's step.
    Returns ``dict(x, y (P, S, T) [m], heading (P, S, T) [rad], alive (P, S, T) bool)``.
    """
    p = xy0.shape[0]
    rep = lambda a: jnp.repeat(jnp.asarray(a, jnp.float32), samples, axis=0)  # noqa: E731
    d = 1 if rmap is None else rmap.n_draws
    draw = jnp.tile(jnp.arange(samples, dtype=jnp.int32) % d, p)
    prog = functools.partial(cliff_program, n_steps=n_steps, dt=dt, beta=beta, speed_rule=speed_rule,
                             lasting=lasting, samples=samples)
    xy, heading, alive = handlers.seed(prog, key)(rep(xy0), rep(speed0), rep(heading0), draw, rmap)
    shape = lambda a: jnp.moveaxis(a, 0, -1).reshape(p, samples, n_steps)  # noqa: E731
    return {"x": shape(xy[..., 0]), "y": shape(xy[..., 1]), "heading": shape(heading), "alive": shape(alive)}
