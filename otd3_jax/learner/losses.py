"""TD3 and double-DQN losses as pure functions (the brax `make_losses` pattern).

TD3 (Fujimoto et al. 2018): clipped double-Q target with target-policy smoothing,
    y = r + gamma * (1 - terminal) * min_i Q'_i(s', clip(mu'(s') + clip(eps, -c, c), -1, 1)),
    eps ~ N(0, sigma^2); critic loss = sum_i mean (Q_i(s, a) - y)^2; actor loss = -mean Q_1(s, mu(s)).
Time-outs are not terminal (the buffer stores `terminal` = arrival or collision only), so the
target bootstraps through them. Double DQN: y = r + gamma (1 - terminal) Q'(s', argmax_a Q(s', a)).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax


def td3_target(reward, terminal, next_obs, key, target_actor: Callable, target_critic: Callable,
               discount, policy_noise: float, noise_clip: float) -> jax.Array:
    """The clipped double-Q target y (B,), with target-policy smoothing; `discount` a float or (B,)
    (an n-step batch's gamma^m, `n_step_batch`)."""
    a_next = target_actor(next_obs)
    noise = jnp.clip(policy_noise * jax.random.normal(key, a_next.shape), -noise_clip, noise_clip)
    a_next = jnp.clip(a_next + noise, -1.0, 1.0)
    q1, q2 = target_critic(next_obs, a_next)
    return reward + discount * (1.0 - terminal.astype(jnp.float32)) * jnp.minimum(q1, q2)


def demo_actor_loss(q: jax.Array, action: jax.Array, demo_action: jax.Array, weight, where=None,
                    scale=None) -> jax.Array:
    """TD3+BC's actor loss (Fujimoto & Gu 2021) with a demonstrator in place of a dataset's actions:
    -mean Q / mean |Q| + weight * mean ||mu(s) - demo(s)||^2, with q (B,), actions (B, A). Dividing by
    mean |Q| (not differentiated) makes `weight` a share of the loss whatever the scale of returns;
    weight 0 is TD3's loss, rescaled (the same direction for Adam). demo_action (K, A) with K <= B
    labels the first K rows only (the batch is a uniform sample, so its first K rows are one too).
    `where` (K,) bool, if given, keeps the imitation term only on those rows (the Q-filter,
    `make_td3_losses`); `scale` (K,), if given, weights each row's imitation term (escape_weight)."""
    lam = 1.0 / (jax.lax.stop_gradient(jnp.mean(jnp.abs(q))) + 1e-6)
    sq = jnp.sum((action[: demo_action.shape[0]] - demo_action) ** 2, -1)
    if where is not None:
        sq = jnp.where(where, sq, 0.0)
    if scale is not None:
        sq = sq * scale
    return -lam * jnp.mean(q) + weight * jnp.mean(sq)


def temporal_smoothness(action: jax.Array, next_action: jax.Array) -> jax.Array:
    """CAPS's temporal smoothness penalty (Mysore et al. 2021): mean ||mu(s_t) - mu(s_t+1)||^2 over the
    batch, actions (B, A). Penalises the jumps between the action bounds that TD3 policies make."""
    return jnp.mean(jnp.sum((action - next_action) ** 2, -1))


def n_step_batch(steps: dict, discount: float) -> dict:
    """n-step transitions (B, ...) from runs of stored steps (B, n, ...) (`buffer.gather_steps`: valid
    (B, n) bool; rewards already scaled, safety overrides already terminal):

        R = sum_{k<m} gamma^k r_k,   y = R + gamma^m (1 - terminal_{m-1}) Q'(next_obs_{m-1}, .)

    m = the steps up to the first terminal one, within the valid run (the same episode, written): a
    time-out ends the run without a terminal, so the target bootstraps from its true last observation.
    Returns the first step's obs, action, overridden and next_obs (as `step_next_obs`); reward R;
    terminal, next_obs of step m-1; `discount` gamma^m (B,)."""
    valid, term = steps["valid"], steps["terminal"]
    n = valid.shape[1]
    terminal_before = jnp.cumsum(term, axis=1) - term  # Terminal steps strictly before step k.
    inc = valid & (terminal_before == 0)
    m = jnp.sum(inc, axis=1)  # >= 1: step 0 is always valid.
    last = jnp.maximum(m - 1, 0)
    rows = jnp.arange(valid.shape[0])
    g = discount ** jnp.arange(n, dtype=jnp.float32)
    return dict(obs=steps["obs"][:, 0], action=steps["action"][:, 0], overridden=steps["overridden"][:, 0],
                reward=jnp.sum(jnp.where(inc, steps["reward"] * g, 0.0), axis=1),
                terminal=term[rows, last], next_obs=steps["next_obs"][rows, last],
                discount=discount ** m.astype(jnp.float32), step_next_obs=steps["next_obs"][:, 0])


def make_td3_losses(actor, critic, discount: float, policy_noise: float, noise_clip: float,
                    demo: Callable | None = None, smooth_weight: float = 0.0, demo_filter: bool = False,
                    demo_rows: int = 0):
    """Returns (critic_loss, actor_loss) closures over the flax modules.

    critic_loss(critic_params, target_actor_params, target_critic_params, batch, key) -> (loss, aux);
      a batch with `discount` (B,) (n-step) uses it in place of `discount`.
    actor_loss(actor_params, critic_params, batch, demo_weight) -> (loss, aux): TD3's, or with a
      demonstrator `demo` (obs (B, D) -> actions (B, A)) `demo_actor_loss`, with `demo_filter` only
      on rows where Q_1(s, demo(s)) > Q_1(s, mu(s)) (Nair et al. 2018's Q-filter), on the first
      `demo_rows` rows of the batch (0: all; a costly demonstrator labels fewer), its labels
      batch["demo"] (B, A) where the batch has them (stored at collection), and only on rows whose
      batch["demo_keep"] (B,) bool holds where the batch has it (learner.demo_skip_unsafe), each weighted by
      batch["demo_scale"] (B,) where the batch has it (learner.escape_weight); plus smooth_weight *
      `temporal_smoothness` when smooth_weight > 0.
    """

    def critic_loss(critic_params, target_actor_params, target_critic_params, batch: dict, key):
        y = td3_target(batch["reward"], batch["terminal"], batch["next_obs"], key,
                       lambda o: actor.apply(target_actor_params, o),
                       lambda o, a: critic.apply(target_critic_params, o, a),
                       batch.get("discount", discount), policy_noise, noise_clip)
        y = jax.lax.stop_gradient(y)
        q1, q2 = critic.apply(critic_params, batch["obs"], batch["action"])
        loss = jnp.mean((q1 - y) ** 2) + jnp.mean((q2 - y) ** 2)
        return loss, dict(q=jnp.mean(q1), target=jnp.mean(y))

    def actor_loss(actor_params, critic_params, batch: dict, demo_weight=0.0):
        a = actor.apply(actor_params, batch["obs"])
        q1, _ = critic.apply(critic_params, batch["obs"], a)
        if demo is None:
            loss = -jnp.mean(q1)
        else:
            rows = slice(0, demo_rows or None)
            labelled = batch["obs"][rows]
            d = batch["demo"][rows] if "demo" in batch else demo(labelled)  # Stored at collection, or now.
            better = None
            if demo_filter:  # Nair et al. 2018's Q-filter: imitate only where the critic rates the demo higher.
                q_demo, _ = critic.apply(critic_params, labelled, d)
                better = jax.lax.stop_gradient(q_demo > q1[: d.shape[0]])
            if "demo_keep" in batch:  # Labels the safety filter would keep.
                kept = batch["demo_keep"][rows]
                better = kept if better is None else better & kept
            scale = batch["demo_scale"][rows] if "demo_scale" in batch else None
            loss = demo_actor_loss(q1, a, d, demo_weight, better, scale)
        if smooth_weight:  # CAPS's temporal term: the action one stored step later.
            a_next = actor.apply(actor_params, batch.get("step_next_obs", batch["next_obs"]))
            loss = loss + smooth_weight * temporal_smoothness(a, a_next)
        return loss, {}

    return critic_loss, actor_loss


def double_dqn_target(reward, terminal, next_obs, q_online: Callable, q_target: Callable,
                      discount) -> jax.Array:
    """y (B,) = r + gamma (1 - terminal) Q_target(s', argmax_a Q_online(s', a))."""
    a_star = jnp.argmax(q_online(next_obs), axis=-1)
    q_next = jnp.take_along_axis(q_target(next_obs), a_star[:, None], axis=-1)[:, 0]
    return reward + discount * (1.0 - terminal.astype(jnp.float32)) * q_next


def make_dqn_loss(qnet, discount: float):
    """dqn_loss(q_params, target_params, batch) -> (loss, aux); batch['action'][:, 0] is the index."""

    def dqn_loss(q_params, target_params, batch: dict):
        y = jax.lax.stop_gradient(double_dqn_target(
            batch["reward"], batch["terminal"], batch["next_obs"],
            lambda o: qnet.apply(q_params, o), lambda o: qnet.apply(target_params, o),
            batch.get("discount", discount)))
        q = qnet.apply(q_params, batch["obs"])
        idx = batch["action"][:, 0].astype(jnp.int32)
        q_a = jnp.take_along_axis(q, idx[:, None], axis=-1)[:, 0]
        return jnp.mean(optax.huber_loss(q_a - y)), dict(q=jnp.mean(q_a), target=jnp.mean(y))

    return dqn_loss


def polyak(target: Any, online: Any, tau: float) -> Any:
    """target <- tau * online + (1 - tau) * target (the *target* parameters move)."""
    return optax.incremental_update(online, target, tau)
