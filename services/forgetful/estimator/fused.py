"""The estimator's inner training loop (minibatch Adam steps) run as compiled JAX code, with the
eager PyTorch loop it must equal.

One job: given a torch estimator built by :func:`forgetful.estimator.models.build`, take a
sequence of Adam steps over given minibatches and put the trained weights back into the module.
Nothing here chooses data, splits or stops early: the caller (``training.py``) decides which rows
or trajectories form each step, so the minibatch order, the losses and the weights of a round are
the caller's, whichever executor runs them.

* :class:`EagerTrainer` is the reference: the plain PyTorch loop (``torch.optim.Adam``), one
  ``forward``/``backward``/``step`` per minibatch.
* :class:`FastTrainer` runs the same steps as ``jax.lax.scan`` over chunks of minibatches, each
  chunk one compiled XLA call (forward, backward and Adam fused, no Python per step). Its
  forward functions are derived from the torch module's own layers and parameter tensors
  (``nn.Sequential`` of ``Linear``/``ReLU``; one-layer ``nn.LSTM``/``nn.GRU`` with torch's gate
  order and biases, then a ``Linear`` head), so there is one definition of each architecture and
  the weights file the rollout actors load is the module's own ``state_dict``. A recurrent
  step runs its recurrence over its own batch's longest trajectory, not its chunk's padding
  (:func:`_scan`; the same weights to the bit).
  Adam is torch's, operation for operation, with its bias corrections in double precision (as
  torch computes them), so the two agree to float rounding (optax's float32 bias corrections
  do not: 1e-3 apart after 200 MLP steps).
* :class:`GroupTrainer` trains several runs' models of one architecture in one compiled call
  (``jax.vmap``), each exactly as its own ``FastTrainer``.
* :func:`make_trainer` returns a ``FastTrainer`` where JAX imports, else an
  ``EagerTrainer``; ``trainer.backend`` says which ran.

Contract of both trainers (the state is one round's optimiser; make a new trainer each round):

* ``run_mlp(X, Y, batches) -> losses``: X (N, D), Y (N, F) float32; ``batches`` an int array
  (steps, B) of row indices or a sequence of index arrays (the last may be shorter); one Adam
  step per batch, in order; the loss of a step is ``F.mse_loss(model(X[idx]), Y[idx])``.
* ``run_seq(x, y, m, batches) -> losses``: x (Ntraj, T, D) padded, y (Ntraj, F), m (Ntraj, T)
  the 0/1 mask of real steps; ``batches`` trajectory indices per step; the loss of a step is
  ``(((model(x_b) - y_b[:, None]) ** 2).mean(-1) * m_b).sum() / m_b.sum()``, the same whatever
  the padding length (padded steps come after the real ones and carry zero weight).
* Repeated ``run_*`` calls continue the same Adam state (epochs of one round).
* ``write_back()`` copies the trained parameters into the torch module (``FastTrainer``; a no-op
  for ``EagerTrainer``, which trains the module in place). ``read_module()`` takes the module's
  current parameters (e.g. after the caller restored a best state), keeping the Adam state.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import torch
from torch import nn

from ..errors import ForgetfulError

#: scan lengths a run of steps is cut into: as many full chunks of the largest as fit, then the
#: remainder in one chunk of the smallest length that holds it, its unused steps skipped
#: (``lax.cond``: they compute nothing and leave the weights and the Adam state as they are). So
#: every step count runs exactly, with at most len(CHUNKS) compiled variants per batch shape, in
#: few calls: a call costs about one recurrent step on top of its steps (docs/benchmarks.md),
#: which (64, 8, 1) paid 9 times for 100 steps and this pays twice.
CHUNKS = (64, 8)
#: recurrent sequences are padded, per chunk, to a multiple of this (capped at the global length),
#: so that a chunk of short trajectories does not pay for the longest one and the number of
#: compiled variants stays small.
SEQ_BUCKET = 64


def _as_batches(batches) -> tuple[np.ndarray, np.ndarray]:
    """(steps, B) indices and (steps, B) 0/1 weights; shorter batches padded with index 0, weight 0."""
    if isinstance(batches, np.ndarray) and batches.ndim == 2:
        idx = batches.astype(np.int64)
        return idx, np.ones(idx.shape, np.float32)
    if isinstance(batches, torch.Tensor) and batches.ndim == 2:
        idx = batches.numpy().astype(np.int64)
        return idx, np.ones(idx.shape, np.float32)
    rows = [np.asarray(b, np.int64).reshape(-1) for b in batches]
    if not rows:
        return np.zeros((0, 1), np.int64), np.zeros((0, 1), np.float32)
    if any(len(r) == 0 for r in rows):
        raise ForgetfulError("an empty minibatch was given (every step needs at least one index)")
    width = max(len(r) for r in rows)
    idx = np.zeros((len(rows), width), np.int64)
    w = np.zeros((len(rows), width), np.float32)
    for i, r in enumerate(rows):
        idx[i, :len(r)] = r
        w[i, :len(r)] = 1.0
    return idx, w


def _batch_list(batches) -> list[np.ndarray]:
    if isinstance(batches, torch.Tensor):
        batches = batches.numpy()
    return [np.asarray(b, np.int64).reshape(-1) for b in batches]


class EagerTrainer:
    """The reference loop: ``torch.optim.Adam`` on the module itself, one eager step per batch."""

    backend = "eager"

    def __init__(self, model: nn.Module, recurrent: bool, lr: float = 1e-3):
        self.model, self.recurrent = model, recurrent
        self.opt = torch.optim.Adam(model.parameters(), lr=lr)

    def run_mlp(self, X, Y, batches) -> np.ndarray:
        X, Y = torch.as_tensor(np.asarray(X, np.float32)), torch.as_tensor(np.asarray(Y, np.float32))
        losses = []
        self.model.train()
        for idx in _batch_list(batches):
            i = torch.from_numpy(idx)
            loss = nn.functional.mse_loss(self.model(X[i]), Y[i])
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            losses.append(loss.item())
        return np.asarray(losses, np.float64)

    def run_seq(self, x, y, m, batches) -> np.ndarray:
        x = torch.as_tensor(np.asarray(x, np.float32))
        y = torch.as_tensor(np.asarray(y, np.float32))
        m = torch.as_tensor(np.asarray(m, np.float32))
        lengths = m.sum(1).to(torch.int64)
        losses = []
        self.model.train()
        for idx in _batch_list(batches):
            i = torch.from_numpy(idx)
            t = int(lengths[i].max())  # padded to this batch's longest trajectory
            xb, yb, mb = x[i, :t], y[i], m[i, :t]
            se = ((self.model(xb) - yb[:, None, :]) ** 2).mean(-1)
            loss = (se * mb).sum() / mb.sum()
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            losses.append(loss.item())
        return np.asarray(losses, np.float64)

    def write_back(self) -> None:
        """The module is trained in place; nothing to copy."""

    def read_module(self) -> None:
        """The optimiser already holds the module's own parameter tensors."""


_JAX = None


def _import_jax():
    """JAX, set up for one CPU thread per process (a Ray actor gets one core); None if it is
    missing. XLA reads its flags when its backend starts, so they are set before the import."""
    global _JAX
    if _JAX is None:
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_cpu_multi_thread_eigen" not in flags:
            os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false"
                                       " intra_op_parallelism_threads=1").strip()
        try:
            import jax
            import jax.numpy as jnp
        except ImportError:
            _JAX = False
        else:
            _JAX = (jax, jnp)
            _persistent_cache(jax)
    return _JAX or None


#: Environment variable (documented for users): where compiled training loops are kept between
#: processes (default: JAX's own ``$JAX_COMPILATION_CACHE_DIR``, else ``~/.cache/forgetful/jax``;
#: ``off`` disables the cache).
CACHE_ENV = "FORGETFUL_JAX_CACHE"


def _persistent_cache(jax) -> None:
    """Keep compiled loops on disk: every run's learner is a new process, and compiling a loop
    takes 3-5 s (an MLP) where a cached one loads in well under a second (docs/benchmarks.md)."""
    where = (os.environ.get(CACHE_ENV) or os.environ.get("JAX_COMPILATION_CACHE_DIR")
             or os.path.join(os.path.expanduser("~"), ".cache", "forgetful", "jax"))
    if where == "off":
        return
    try:
        os.makedirs(where, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    except (OSError, AttributeError, ValueError):  # unwritable home, or a JAX without the options
        pass


def jax_available() -> bool:
    return _import_jax() is not None


def _mlp_structure(model: nn.Module) -> list[tuple[str, str | None]]:
    """The MLP as (op, parameter prefix) read from the module: ``linear`` or ``relu``."""
    net = getattr(model, "net", None)
    if not isinstance(net, nn.Sequential):
        raise ForgetfulError(f"fast training supports MLPs as nn.Sequential under .net, not {type(model).__name__}")
    ops = []
    for name, layer in net.named_children():
        if isinstance(layer, nn.Linear) and layer.bias is not None:
            ops.append(("linear", f"net.{name}."))
        elif isinstance(layer, nn.ReLU):
            ops.append(("relu", None))
        else:
            raise ForgetfulError(f"fast training has no rule for layer {type(layer).__name__} of the MLP")
    return ops


def _rnn_structure(model: nn.Module) -> str:
    rnn, head = getattr(model, "rnn", None), getattr(model, "head", None)
    if not isinstance(rnn, (nn.LSTM, nn.GRU)) or not isinstance(head, nn.Linear):
        raise ForgetfulError(f"fast training supports .rnn (LSTM/GRU) + .head (Linear), not {type(model).__name__}")
    if rnn.num_layers != 1 or rnn.bidirectional or not rnn.batch_first or not rnn.bias or rnn.proj_size:
        raise ForgetfulError("fast training supports one-layer, one-direction, batch_first recurrent layers "
                             "with biases")
    return "lstm" if isinstance(rnn, nn.LSTM) else "gru"


def _forward_fns(model: nn.Module, recurrent: bool):
    """A pure function ``f(params, x)`` equal to ``model(x)``; ``params`` keyed like
    ``model.named_parameters()``."""
    jax, jnp = _import_jax()
    if not recurrent:
        ops = _mlp_structure(model)

        def mlp(p, x):
            for op, pre in ops:
                x = x @ p[pre + "weight"].T + p[pre + "bias"] if op == "linear" else jax.nn.relu(x)
            return x
        return mlp

    kind = _rnn_structure(model)
    seq_prefix, seq_whole = _lstm_seq() if kind == "lstm" else _gru_seq()

    def rnn(p, x, length=None):  # x (B, T, D) -> (B, T, F); the recurrence over x's first ``length`` steps (all: None)
        B, T, D = x.shape
        # the input projections of every step in one 2-D product (they do not depend on the
        # state), time-major for the scan
        xt = jnp.swapaxes(x, 0, 1).reshape(T * B, D)
        gi = (xt @ p["rnn.weight_ih_l0"].T + p["rnn.bias_ih_l0"]).reshape(T, B, -1)
        w_hh, b_hh = p["rnn.weight_hh_l0"], p["rnn.bias_hh_l0"]
        hs = (seq_whole(w_hh, b_hh, gi) if length is None else seq_prefix(w_hh, b_hh, gi, length)).reshape(T * B, -1)
        out = (hs @ p["head.weight"].T + p["head.bias"]).reshape(T, B, -1)
        return jnp.swapaxes(out, 0, 1)
    return rnn


def _scan(cell, init, xs, length, unroll: int, reverse: bool = False):
    """``jax.lax.scan(cell, init, xs, reverse=reverse, unroll=unroll)``'s outputs over all T steps
    of ``xs`` (``length`` None), or over its first ``m`` steps only, ``m`` = ``length`` (traced)
    rounded up to a multiple of ``unroll`` (the steps an iteration), the outputs after them zeros:
    forward, those of the scan; in reverse, those of a reverse scan over ``xs[:m]`` (zero-padded
    past T) from ``init``. A trajectory's padding (mask 0) needs no recurrence: its outputs get no
    weight in the loss, and the backward pass's carry through it is exactly zero, so that reverse
    scan gives the whole one's numbers and a round's weights come out the same to the bit
    (measured on LunarLander rounds, docs/benchmarks.md; a variant that started the reverse scan
    exactly at ``length`` did not: the LSTM's weights moved in their last bits). A ``length`` that
    covers all T steps takes the whole scan (a ``lax.cond``): on trajectories that all last as
    long, the loop ran up to 15% slower than the scan."""
    jax, jnp = _import_jax()

    def whole(xs):
        return jax.lax.scan(cell, init, xs, reverse=reverse, unroll=unroll)[1]
    if length is None:
        return whole(xs)
    return jax.lax.cond(length >= jax.tree_util.tree_leaves(xs)[0].shape[0], whole,
                        lambda xs: _prefix(cell, init, xs, length, unroll, reverse), xs)


def _prefix(cell, init, xs, length, unroll: int, reverse: bool):
    """:func:`_scan` over the first ``length`` steps (rounded up to the unroll): a loop of that many
    iterations, each step's input read and its output written at its index."""
    jax, jnp = _import_jax()
    tmap = jax.tree_util.tree_map
    T = jax.tree_util.tree_leaves(xs)[0].shape[0]
    Tp = -(-T // unroll) * unroll
    xs = tmap(lambda a: jnp.pad(a, [(0, Tp - T)] + [(0, 0)] * (a.ndim - 1)), xs)
    out = jax.eval_shape(lambda c, x: cell(c, x)[1], init, tmap(lambda a: a[0], xs))
    ys = tmap(lambda o: jnp.zeros((Tp,) + o.shape, o.dtype), out)
    blocks = (jnp.minimum(length, T) + unroll - 1) // unroll

    def body(k, state):
        carry, ys = state
        for u in range(unroll):
            t = (blocks * unroll - 1 - (k * unroll + u)) if reverse else k * unroll + u
            carry, y = cell(carry, tmap(lambda a: jax.lax.dynamic_index_in_dim(a, t, keepdims=False), xs))
            ys = tmap(lambda Y, v: jax.lax.dynamic_update_index_in_dim(Y, v, t, 0), ys, y)
        return carry, ys
    _, ys = jax.lax.fori_loop(0, blocks, body, (init, ys))
    return tmap(lambda Y: Y[:T], ys)


def _with_vjp(forward, backward):
    """``(seq_prefix, seq_whole)``: ``hs = seq_prefix(w_hh, b_hh, gi, length)`` (the recurrence
    over the first ``length`` steps) and ``hs = seq_whole(w_hh, b_hh, gi)`` (over all), each with
    the hand-written backward pass. ``forward(w_hh, b_hh, gi, length)`` returns ``(hs, ...)``, all
    of it kept for ``backward(w_hh, saved, length, d_hs) -> (d_w_hh, d_b_hh, d_gi)``."""
    jax, _ = _import_jax()

    @jax.custom_vjp
    def seq_prefix(w_hh, b_hh, gi, length):
        return forward(w_hh, b_hh, gi, length)[0]

    def fwd_prefix(w_hh, b_hh, gi, length):
        saved = forward(w_hh, b_hh, gi, length)
        return saved[0], (w_hh, saved, length)

    def bwd_prefix(res, d_hs):
        w_hh, saved, length = res
        # an integer argument has no cotangent: float0 zeros of its shape
        return (*backward(w_hh, saved, length, d_hs), np.zeros(np.shape(length), dtype=jax.dtypes.float0))
    seq_prefix.defvjp(fwd_prefix, bwd_prefix)

    @jax.custom_vjp
    def seq_whole(w_hh, b_hh, gi):
        return forward(w_hh, b_hh, gi, None)[0]

    def fwd_whole(w_hh, b_hh, gi):
        saved = forward(w_hh, b_hh, gi, None)
        return saved[0], (w_hh, saved)

    def bwd_whole(res, d_hs):
        return backward(res[0], res[1], None, d_hs)
    seq_whole.defvjp(fwd_whole, bwd_whole)
    return seq_prefix, seq_whole


#: time steps per iteration of the GRU's scans: 8 tripled the compile time (4 s to 13 s a chunk
#: shape) and gave no measurable speed (1.39 against 1.52 ms a step, measured on the LSTM's
#: earlier scans, which carried eight arrays a step)
UNROLL = 1
#: the LSTM's scans carry three arrays a step forward and four back; unrolled 4 steps an iteration
#: they ran 1.15-1.2x faster than the eight-array scans at unroll 1 (docs/benchmarks.md)
LSTM_UNROLL = 4


def _lstm_seq():
    """``(seq_prefix, seq_whole)`` (:func:`_with_vjp`): torch's one-layer LSTM from zero state over
    the projected inputs ``gi`` (T, B, 4H) (gate order i, f, g, o), with a hand-written backward
    pass (BPTT).
    The forward scan keeps h, c and the four gate activations of each step; everything of the
    backward pass that does not depend on its carry is computed over all steps at once, so the
    reverse scan carries only (dh, dc) and does one elementwise product and one (B, 4H) x (4H, H)
    product per step; the weight gradients are one product over all steps afterwards."""
    jax, jnp = _import_jax()
    sig = jax.nn.sigmoid

    def forward(w_hh, b_hh, gi, length):
        H = w_hh.shape[1]
        w_t = w_hh.T

        def cell(carry, g_in):
            h, c = carry
            g = g_in + h @ w_t + b_hh
            s = sig(g)
            i, f, o = s[:, :H], s[:, H:2 * H], s[:, 3 * H:]
            gg = jnp.tanh(g[:, 2 * H:3 * H])
            c_new = f * c + i * gg
            h_new = o * jnp.tanh(c_new)
            return (h_new, c_new), (h_new, c_new, jnp.concatenate([i, f, gg, o], axis=-1))
        z = jnp.zeros((gi.shape[1], H), gi.dtype)
        return _scan(cell, (z, z), gi, length, LSTM_UNROLL)

    def backward(w_hh, saved, length, d_hs):
        hs, cs, acts = saved
        H = w_hh.shape[1]
        zero = jnp.zeros_like(hs[:1])
        h_prev, c_prev = jnp.concatenate([zero, hs[:-1]]), jnp.concatenate([zero, cs[:-1]])
        i, f, gg, o = acts[..., :H], acts[..., H:2 * H], acts[..., 2 * H:3 * H], acts[..., 3 * H:]
        tc = jnp.tanh(cs)
        dc_from_dh = o * (1.0 - tc * tc)  # dc += dh * this
        # d(pre-activation) = [dc, dc, dc, dh] * this, gate by gate
        gate = jnp.concatenate([gg * i * (1.0 - i), c_prev * f * (1.0 - f), i * (1.0 - gg * gg),
                                tc * o * (1.0 - o)], axis=-1)

        def cell(carry, xs):
            dh_next, dc_next = carry
            dh_out, dc_dh, gate_t, f_t = xs
            dh = dh_out + dh_next
            dc = dc_next + dh * dc_dh
            da = jnp.concatenate([dc, dc, dc, dh], axis=-1) * gate_t
            return (da @ w_hh, dc * f_t), da
        z = jnp.zeros((d_hs.shape[1], H), d_hs.dtype)
        da = _scan(cell, (z, z), (d_hs, dc_from_dh, gate, f), length, LSTM_UNROLL, reverse=True)
        d_w = jnp.einsum("tbg,tbh->gh", da, h_prev)
        return d_w, da.sum((0, 1)), da
    return _with_vjp(forward, backward)


def _gru_seq():
    """``(seq_prefix, seq_whole)`` (:func:`_with_vjp`): torch's one-layer GRU from zero state over
    the projected inputs ``gi`` (T, B, 3H) (gate order r, z, n; ``n = tanh(i_n + r * (W_hn h + b_hn))``), with a
    hand-written backward pass as for the LSTM."""
    jax, jnp = _import_jax()
    sig = jax.nn.sigmoid

    def forward(w_hh, b_hh, gi, length):
        H = w_hh.shape[1]
        w_t = w_hh.T

        def cell(h, g_in):
            gh = h @ w_t + b_hh
            r = sig(g_in[:, :H] + gh[:, :H])
            z = sig(g_in[:, H:2 * H] + gh[:, H:2 * H])
            hn = gh[:, 2 * H:]
            n = jnp.tanh(g_in[:, 2 * H:] + r * hn)
            h_new = (1.0 - z) * n + z * h
            return h_new, (h_new, h, r, z, n, hn)
        return _scan(cell, jnp.zeros((gi.shape[1], H), gi.dtype), gi, length, UNROLL)

    def backward(w_hh, saved, length, d_hs):
        _, h_prev, r, z, n, hn = saved
        H = w_hh.shape[1]

        def cell(dh_next, xs):
            dh_out, hp, r, z, n, hn = xs
            dh = dh_out + dh_next
            dan = dh * (1.0 - z) * (1.0 - n * n)
            dar = dan * hn * r * (1.0 - r)
            daz = dh * (hp - n) * z * (1.0 - z)
            dgh = jnp.concatenate([dar, daz, dan * r], axis=-1)
            dgi = jnp.concatenate([dar, daz, dan], axis=-1)
            return dh * z + dgh @ w_hh, (dgi, dgh)
        dgi, dgh = _scan(cell, jnp.zeros((d_hs.shape[1], H), d_hs.dtype), (d_hs, h_prev, r, z, n, hn), length,
                         UNROLL, reverse=True)
        return jnp.einsum("tbg,tbh->gh", dgh, h_prev), dgh.sum((0, 1)), dgi
    return _with_vjp(forward, backward)


_COMPILED: dict = {}


def _chunk_fn(model: nn.Module, recurrent: bool, lr: float):
    """Jitted ``(params, (m, v), step_size, bc2_sqrt, *data) -> (params, (m, v), losses)`` scanning
    its steps, for one model and (vmapped) for a group; cached per architecture and learning rate
    (jit then caches per shape)."""
    key = (_structure_key(model, recurrent), float(lr))
    if key in _COMPILED:
        return _COMPILED[key]
    jax, jnp = _import_jax()
    fwd = _forward_fns(model, recurrent)
    tmap = jax.tree_util.tree_map

    def make_run(group: bool):
        if recurrent:
            def loss_fn(p, xb, yb, mb):
                # one model: the recurrence runs over the batch's longest trajectory only, not the
                # chunk's padded length (the steps after it carry no weight and give no
                # gradient). A group keeps the whole scans: under vmap a loop whose length differs
                # by model copies every model's whole state at each step (17x slower, measured),
                # and one length for all (their longest) gained nothing on LunarLander's data
                length = None if group else (mb > 0).sum(1).max()
                se = ((fwd(p, xb, length) - yb[:, None, :]) ** 2).mean(-1)
                return (se * mb).sum() / mb.sum()
        else:
            def loss_fn(p, xb, yb, wb):
                se = ((fwd(p, xb) - yb) ** 2).mean(-1)  # per row, mean over features
                return (se * wb).sum() / wb.sum()

        grad = jax.value_and_grad(loss_fn)

        def step(carry, data):
            p, (m, v) = carry
            (step_size, bc2_sqrt), batch = data[:2], data[2:]
            loss, g = grad(p, *batch)
            # torch.optim.Adam (foreach, no weight decay, no amsgrad), operation for operation:
            # m.lerp_(g, 1 - beta1); v.mul_(beta2).addcmul_(g, g, 1 - beta2);
            # p.addcdiv_(m, v.sqrt() / sqrt(bc2) + eps, value=-lr / bc1)
            m = tmap(lambda m_, g_: m_ + (1 - BETAS[0]) * (g_ - m_), m, g)
            v = tmap(lambda v_, g_: v_ * BETAS[1] + (1 - BETAS[1]) * (g_ * g_), v, g)
            p = tmap(lambda p_, m_, v_: p_ - step_size * (m_ / (jnp.sqrt(v_) / bc2_sqrt + EPS)), p, m, v)
            return (p, (m, v)), loss

        def skip(carry, data):  # an unused step of the last chunk: nothing changes
            return carry, jnp.zeros((), data[0].dtype)

        def body(carry, data):
            return jax.lax.cond(data[0], step, skip, carry, data[1:])

        def run(p, s, active, step_size, bc2_sqrt, *data):
            (p, s), losses = jax.lax.scan(body, (p, s), (active, step_size, bc2_sqrt, *data))
            return p, s, losses
        return run

    # one run, and several runs' models of this architecture at once (stacked on a leading axis;
    # the step scalars and the active flags are shared, since every model of a group takes the
    # same number of steps, so the skip stays a branch under vmap)
    _COMPILED[key] = (jax.jit(make_run(False)),
                      jax.jit(jax.vmap(make_run(True), in_axes=(0, 0, None, None, None) + (0,) * 3)))
    return _COMPILED[key]


#: torch.optim.Adam's defaults
BETAS, EPS = (0.9, 0.999), 1e-8


def _structure_key(model: nn.Module, recurrent: bool) -> tuple:
    return (type(model).__name__, recurrent,
            tuple((n, tuple(p.shape)) for n, p in model.named_parameters()),
            _rnn_structure(model) if recurrent else tuple(op for op, _ in _mlp_structure(model)))


def _chunks(steps: int) -> list[tuple[int, int, int]]:
    """(start, steps, length) of consecutive scans covering ``steps``: full chunks of the largest
    of ``CHUNKS``, then the remainder in the smallest chunk length that holds it."""
    big = CHUNKS[0]
    out = [(i, big, big) for i in range(0, steps - steps % big, big)]
    rest = steps % big
    if rest:
        out.append((steps - rest, rest, min(c for c in CHUNKS if c >= rest)))
    return out


def _pad_steps(a: np.ndarray, length: int, fill=0) -> np.ndarray:
    """``a`` (steps, ...) padded along its first axis to ``length`` with ``fill``."""
    if len(a) == length:
        return a
    return np.concatenate([a, np.full((length - len(a),) + a.shape[1:], fill, a.dtype)])


def _step_scalars(lr: float, done: int, n: int, length: int, dtype) -> tuple[np.ndarray, ...]:
    """(active, step_size, bc2_sqrt) of a chunk of ``length`` whose first ``n`` steps are Adam
    steps ``done + 1 ... done + n``. The bias corrections are computed in double precision on the
    host, as torch computes them from a Python float step count (in float32, 1 - 0.999**t is off
    by ~1e-5 relative at t = 1); the unused steps get the last real step's (they are skipped)."""
    t = np.arange(done + 1, done + length + 1, dtype=np.float64)
    t[n:] = done + n
    step_size = (lr / (1.0 - BETAS[0] ** t)).astype(dtype)
    bc2_sqrt = np.sqrt(1.0 - BETAS[1] ** t).astype(dtype)
    return np.arange(length) < n, step_size, bc2_sqrt


class FastTrainer:
    """The eager loop's steps as compiled JAX scans over chunks of minibatches (see module doc).

    ``dtype`` is the working precision (float32, as the torch module; float64 only inside
    ``jax.enable_x64`` with a float64 module, for the equivalence test).
    """

    backend = "jax"

    def __init__(self, model: nn.Module, recurrent: bool, lr: float = 1e-3, dtype=np.float32):
        mods = _import_jax()
        if mods is None:
            raise ForgetfulError("FastTrainer needs jax (pip install 'forgetful[brax]'); "
                                 "make_trainer falls back to EagerTrainer")
        self._jax, self._jnp = mods
        self.model, self.recurrent, self.lr, self.dtype = model, recurrent, float(lr), np.dtype(dtype)
        self._run = _chunk_fn(model, recurrent, lr)[0]
        self._cpu = self._jax.devices("cpu")[0]
        self.read_module()
        zeros = {n: self._jax.device_put(np.zeros(p.shape, self.dtype), self._cpu) for n, p in self._params.items()}
        self._state = (zeros, dict(zeros))
        self.steps = 0  # Adam steps taken this round (torch's ``state["step"]``)

    def read_module(self) -> None:
        self._params = {n: self._jax.device_put(p.detach().cpu().numpy().astype(self.dtype), self._cpu)
                        for n, p in self.model.named_parameters()}

    def write_back(self) -> None:
        with torch.no_grad():
            for n, p in self.model.named_parameters():
                p.copy_(torch.from_numpy(np.array(self._params[n])))

    def _scan(self, n: int, parts: Sequence[np.ndarray]):
        """One compiled call over a chunk whose first ``n`` steps are real; their losses."""
        scalars = _step_scalars(self.lr, self.steps, n, len(parts[0]), self.dtype)
        dev = [self._jax.device_put(a, self._cpu) for a in (*scalars, *parts)]
        self._params, self._state, losses = self._run(self._params, self._state, *dev)
        self.steps += n
        return losses[:n]

    def run_mlp(self, X, Y, batches) -> np.ndarray:
        X, Y = np.asarray(X, self.dtype), np.asarray(Y, self.dtype)
        idx, w = _as_batches(batches)
        w = w.astype(self.dtype)
        out = []
        for a, n, length in _chunks(len(idx)):
            # the unused steps of the last chunk: row 0 with weight 1 (skipped, never computed)
            ii, ww = _pad_steps(idx[a:a + n], length), _pad_steps(w[a:a + n], length, 1)
            out.append(self._scan(n, (X[ii], Y[ii], ww)))
        return np.concatenate([np.asarray(o, np.float64) for o in out]) if out else np.zeros(0)

    def run_seq(self, x, y, m, batches) -> np.ndarray:
        x, y, m = np.asarray(x, self.dtype), np.asarray(y, self.dtype), np.asarray(m, self.dtype)
        idx, w = _as_batches(batches)
        w = w.astype(self.dtype)
        lengths = m.sum(1).astype(np.int64)
        T = x.shape[1]
        out = []
        for a, n, length in _chunks(len(idx)):
            t = min(T, -(-int(lengths[idx[a:a + n]].max()) // SEQ_BUCKET) * SEQ_BUCKET)
            # the padded trajectories of a short batch: index 0 with mask 0 (no weight in the
            # loss); the unused steps of the last chunk: index 0 with weight 1 (skipped)
            ii, ww = _pad_steps(idx[a:a + n], length), _pad_steps(w[a:a + n], length, 1)
            out.append(self._scan(n, (x[ii, :t], y[ii], m[ii, :t] * ww[:, :, None])))
        return np.concatenate([np.asarray(o, np.float64) for o in out]) if out else np.zeros(0)


class GroupTrainer:
    """Several runs' estimators of one architecture trained together: each model takes its own
    steps on its own data, exactly as its own :class:`FastTrainer` would, but all models' steps
    run in one compiled call (``jax.vmap`` over the models), so the fixed cost of each step (the
    sequential time loop of a recurrent model at a batch of 2) is paid once for the group.

    ``run_mlp(data, batches)`` and ``run_seq(data, batches)`` take one ``(X, Y)`` or ``(x, y, m)``
    and one batch list per model; every model must take the same number of steps.
    """

    backend = "jax-group"

    def __init__(self, models: Sequence[nn.Module], recurrent: bool, lr: float = 1e-3):
        if not models:
            raise ForgetfulError("a training group needs at least one model")
        keys = {_structure_key(m, recurrent) for m in models}
        if len(keys) != 1:
            raise ForgetfulError("a training group's models must share one architecture and size")
        self.trainers = [FastTrainer(m, recurrent, lr) for m in models]
        self._jax, self._jnp = self.trainers[0]._jax, self.trainers[0]._jnp
        self._run = _chunk_fn(models[0], recurrent, lr)[1]
        self.recurrent = recurrent
        stack = lambda trees: {k: self._jnp.stack([t[k] for t in trees]) for k in trees[0]}  # noqa: E731
        self._params = stack([t._params for t in self.trainers])
        self._state = (stack([t._state[0] for t in self.trainers]), stack([t._state[1] for t in self.trainers]))
        self.steps = 0

    def write_back(self) -> None:
        for i, t in enumerate(self.trainers):
            t._params = {k: v[i] for k, v in self._params.items()}
            t.write_back()

    def _scan(self, n: int, parts: Sequence[np.ndarray]) -> np.ndarray:
        scalars = _step_scalars(self.trainers[0].lr, self.steps, n, parts[0].shape[1], np.float32)
        self._params, self._state, losses = self._run(self._params, self._state, *scalars, *parts)
        self.steps += n
        return np.asarray(losses, np.float64)[:, :n]  # (models, steps)

    def _batches(self, batches) -> list[tuple[np.ndarray, np.ndarray]]:
        out = [_as_batches(b) for b in batches]
        if len(out) != len(self.trainers) or len({i.shape[0] for i, _ in out}) != 1:
            raise ForgetfulError(f"a training group of {len(self.trainers)} models needs one batch list per "
                                 f"model, all of the same number of steps")
        width = max(i.shape[1] for i, _ in out)
        return [(np.pad(i, ((0, 0), (0, width - i.shape[1]))), np.pad(w, ((0, 0), (0, width - w.shape[1]))))
                for i, w in out]

    def run_mlp(self, data, batches) -> np.ndarray:
        data = [(np.asarray(X, np.float32), np.asarray(Y, np.float32)) for X, Y in data]
        bw = self._batches(batches)
        out = []
        for a, n, length in _chunks(len(bw[0][0])):
            parts = []
            for (X, Y), (i, w) in zip(data, bw):
                ii, ww = _pad_steps(i[a:a + n], length), _pad_steps(w[a:a + n], length, 1)
                parts.append((X[ii], Y[ii], ww))
            out.append(self._scan(n, [np.stack(p) for p in zip(*parts)]))
        return np.concatenate(out, axis=1) if out else np.zeros((len(data), 0))

    def run_seq(self, data, batches) -> np.ndarray:
        data = [tuple(np.asarray(a, np.float32) for a in d) for d in data]
        bw = self._batches(batches)
        T = max(x.shape[1] for x, _, _ in data)
        out = []
        for a, n, length in _chunks(len(bw[0][0])):
            need = max(int(m.sum(1)[i[a:a + n]].max()) for (_, _, m), (i, _) in zip(data, bw))
            t = min(T, -(-need // SEQ_BUCKET) * SEQ_BUCKET)
            parts = []
            for (x, y, m), (i, w) in zip(data, bw):
                ii, ww = _pad_steps(i[a:a + n], length), _pad_steps(w[a:a + n], length, 1)
                xb, mb = x[ii, :t], m[ii, :t] * ww[:, :, None]
                if xb.shape[2] < t:  # a model whose trajectories are all shorter than the group's
                    xb = np.pad(xb, ((0, 0), (0, 0), (0, t - xb.shape[2]), (0, 0)))
                    mb = np.pad(mb, ((0, 0), (0, 0), (0, t - mb.shape[2])))
                parts.append((xb, y[ii], mb))
            out.append(self._scan(n, [np.stack(p) for p in zip(*parts)]))
        return np.concatenate(out, axis=1) if out else np.zeros((len(data), 0))


def make_trainer(model: nn.Module, recurrent: bool, lr: float = 1e-3, backend: str = "auto"):
    """A ``FastTrainer`` where JAX imports (``backend`` "auto" or "jax"), else an ``EagerTrainer``."""
    if backend not in ("auto", "jax", "eager"):
        raise ForgetfulError(f"unknown training backend {backend!r}; valid: auto, jax, eager")
    if backend == "eager" or (backend == "auto" and not jax_available()):
        return EagerTrainer(model, recurrent, lr)
    return FastTrainer(model, recurrent, lr)
