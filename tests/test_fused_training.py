"""The compiled training loop (``estimator.fused.FastTrainer``) takes the same steps as the eager
PyTorch loop: same minibatches in the same order, same Adam, losses and weights equal to 1e-4
relative after a round, for all four estimators; its weights go back into the torch module and
load where the rollout actors load them."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from forgetful.errors import ForgetfulError
from forgetful.estimator.features import HistoryLayout
from forgetful.estimator.fused import EagerTrainer, FastTrainer, GroupTrainer, jax_available, make_trainer
from forgetful.estimator.models import ARCHITECTURES, EstimatorSpec, build
from forgetful.estimator.training import Example, TrainConfig, train_round, train_rounds_together
from forgetful.estimator.weights import EstimatorIdentity, load_weights, serialise

pytestmark = pytest.mark.skipif(not jax_available(), reason="jax is not installed (the eager loop is used)")

D, F = 19, 2  # pendulum's history window (k = 4) and two context features


def _trajectories(rng, n: int, T: int = 100, short: bool = True):
    """Windows whose first inputs carry the target context (what an estimator learns), lengths
    varying (episodes ending early: 65 to T steps, so that a compiled chunk pads to T and the test
    compiles few shapes), padded to ``T`` with a 0/1 mask."""
    c = rng.uniform(0.5, 1.5, size=(n, F)).astype(np.float32)
    x = (0.5 * rng.normal(size=(n, T, D))).astype(np.float32)
    x[:, :, :F] += c[:, None, :]
    lengths = rng.integers(65, T + 1, n) if short else np.full(n, T)
    m = (np.arange(T)[None, :] < lengths[:, None]).astype(np.float32)
    return x * m[:, :, None], c, m


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


def _assert_same_round(arch: str, m_eager, m_fast, le, lf) -> None:
    np.testing.assert_allclose(lf, le, rtol=1e-4, err_msg=f"{arch}: per-step losses")
    for (name, pe), pf in zip(m_eager.named_parameters(), m_fast.parameters()):
        assert _rel(pf.detach(), pe.detach()) < 1e-4, (arch, name, _rel(pf.detach(), pe.detach()))
        assert float((pf - pe).detach().abs().max()) <= 1e-4 * float(pe.detach().abs().max()) + 1e-7, (arch, name)


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_a_round_equals_the_eager_loop(arch: str) -> None:
    rng = np.random.default_rng(3)
    torch.manual_seed(3)
    m_eager = build(EstimatorSpec(arch, D, F))
    m_fast = copy.deepcopy(m_eager)
    recurrent = EstimatorSpec(arch, D, F).recurrent
    eager, fast = EagerTrainer(m_eager, recurrent), FastTrainer(m_fast, recurrent)
    if not recurrent:
        # the authors' MLP round: 200 steps of batch 64 (the last one shorter here), as two calls
        # (the Adam state carries over, as across the epochs of a round)
        x, c, m = _trajectories(rng, 150, short=False)
        X, Y = x.reshape(-1, D), np.repeat(c, 100, axis=0)
        perm = rng.permutation(len(X))
        batches = [perm[i * 64:(i + 1) * 64] for i in range(199)] + [perm[199 * 64:199 * 64 + 40]]
        le = np.concatenate([eager.run_mlp(X, Y, batches[:120]), eager.run_mlp(X, Y, batches[120:])])
        lf = np.concatenate([fast.run_mlp(X, Y, batches[:120]), fast.run_mlp(X, Y, batches[120:])])
    else:
        # 100 steps of 2 trajectories of varying length, then a last batch of 1, as two calls
        x, c, m = _trajectories(rng, 40)
        batches = [rng.permutation(40)[:2] for _ in range(100)] + [np.array([7])]
        le = np.concatenate([eager.run_seq(x, c, m, batches[:60]), eager.run_seq(x, c, m, batches[60:])])
        lf = np.concatenate([fast.run_seq(x, c, m, batches[:60]), fast.run_seq(x, c, m, batches[60:])])
    assert len(le) == len(lf) == len(batches) and fast.steps == len(batches)
    assert le[-20:].mean() < le[:20].mean()  # it learned something: the comparison is not of idle steps
    fast.write_back()
    _assert_same_round(arch, m_eager, m_fast, le, lf)


def test_an_int_array_of_batches_equals_the_list_form() -> None:
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    a = build(EstimatorSpec("mlp-narrow", D, F))
    b = copy.deepcopy(a)
    X, Y = rng.normal(size=(500, D)).astype(np.float32), rng.uniform(0.5, 1.5, (500, F)).astype(np.float32)
    idx = rng.integers(0, 500, size=(24, 64))
    la = FastTrainer(a, False).run_mlp(X, Y, idx)
    lb = FastTrainer(b, False).run_mlp(X, Y, list(idx))
    np.testing.assert_array_equal(la, lb)


@pytest.mark.parametrize("arch", ["lstm", "gru"])
def test_padding_length_does_not_change_a_recurrent_round(arch: str) -> None:
    """The same trajectories padded to 100 or to 300 steps: the same losses (padding is masked and
    comes after the real steps), for the eager loop and the compiled one."""
    rng = np.random.default_rng(1)
    x, c, m = _trajectories(rng, 10)
    x300 = np.concatenate([x, np.zeros((10, 200, D), np.float32)], axis=1)
    m300 = np.concatenate([m, np.zeros((10, 200), np.float32)], axis=1)
    batches = [rng.permutation(10)[:2] for _ in range(8)]
    torch.manual_seed(1)
    base = build(EstimatorSpec(arch, D, F))
    runs = {}
    for name, cls in (("eager", EagerTrainer), ("fast", FastTrainer)):
        for T, (xx, mm) in ((100, (x, m)), (300, (x300, m300))):
            runs[name, T] = cls(copy.deepcopy(base), True).run_seq(xx, c, mm, batches)
    np.testing.assert_allclose(runs["eager", 300], runs["eager", 100], rtol=1e-6)
    np.testing.assert_allclose(runs["fast", 300], runs["fast", 100], rtol=1e-6)
    np.testing.assert_allclose(runs["fast", 100], runs["eager", 100], rtol=1e-4)


@pytest.mark.parametrize("unroll", [1, 4])
@pytest.mark.parametrize("reverse", [False, True])
def test_a_scan_over_the_first_steps_equals_the_whole_scan_there(unroll: int, reverse: bool) -> None:
    """``_scan`` with a length n: over its first m steps (n rounded up to the unroll), the whole
    scan's outputs (forward) or a reverse scan's over ``xs[:m]`` (zero-padded past T) from the same
    zero carry; zeros after m. Lengths that are not multiples of the unroll, 0, T, beyond T."""
    import jax
    import jax.numpy as jnp

    from forgetful.estimator.fused import _scan

    T, B, H = 13, 2, 3
    xs = jnp.asarray(np.random.default_rng(0).normal(size=(T, B, H)), jnp.float32)

    def cell(h, x):
        h = jnp.tanh(h * 0.9 + x)
        return h, (h, 2.0 * h)

    h0 = jnp.zeros((B, H), jnp.float32)
    run = jax.jit(lambda xs, n: _scan(cell, h0, xs, n, unroll, reverse))
    padded = jnp.concatenate([xs, jnp.zeros((unroll, B, H), jnp.float32)])
    for n in (0, 1, 5, 12, 13, 40):
        got = run(xs, jnp.int32(n))
        m = -(-min(n, T) // unroll) * unroll
        if reverse:
            want = jax.lax.scan(cell, h0, padded[:m], reverse=True)[1]
        else:
            want = jax.lax.scan(cell, h0, xs, unroll=unroll)[1]
        k = min(m, T)
        for g, w in zip(got, want):
            assert g.shape == (T, B, H)
            np.testing.assert_array_equal(np.asarray(g[:k]), np.asarray(w[:k]))
            assert not np.asarray(g[k:]).any(), (n, "steps after the last block must stay zero")
    whole = _scan(cell, h0, xs, None, unroll, reverse)
    np.testing.assert_array_equal(np.asarray(whole[0]), np.asarray(jax.lax.scan(cell, h0, xs, reverse=reverse,
                                                                                unroll=unroll)[1][0]))


def test_written_back_weights_load_as_the_rollout_actors_load_them() -> None:
    rng = np.random.default_rng(2)
    spec = EstimatorSpec("lstm", D, F)
    model = build(spec)
    fast = FastTrainer(model, True)
    x, c, m = _trajectories(rng, 6)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    fast.run_seq(x, c, m, [[0, 1], [2, 3], [4, 5]])
    fast.write_back()
    assert all(not torch.equal(before[k], v) for k, v in model.state_dict().items())
    ident = EstimatorIdentity("r", spec, HistoryLayout(3, 1, 4, False), "pendulum", ("g", "l"), (10.0, 1.0))
    manifest, blob = serialise(model, ident, 1, 1)
    loaded, _ = load_weights(manifest, blob, ident)
    xt = torch.from_numpy(x[:2])
    with torch.no_grad():
        assert torch.equal(loaded(xt), model(xt))
    # read_module takes parameters the caller set (a restored best state), the Adam state stays
    model.load_state_dict(before)
    fast.read_module()
    fast.write_back()
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_a_group_of_runs_trains_each_model_as_the_eager_loop_would() -> None:
    """Two runs' LSTMs, each with its own data and minibatches (one of shorter trajectories),
    trained in one compiled call: each equals its own eager loop."""
    rng = np.random.default_rng(4)
    torch.manual_seed(4)
    models = [build(EstimatorSpec("lstm", D, F)) for _ in range(2)]
    data = [_trajectories(rng, 12), _trajectories(rng, 12, T=80)]
    batches = [[rng.permutation(12)[:2] for _ in range(8)] for _ in range(2)]
    ref = [EagerTrainer(copy.deepcopy(m), True) for m in models]
    group = GroupTrainer([copy.deepcopy(m) for m in models], True)
    lg = group.run_seq(data, batches)
    group.write_back()
    for k in range(2):
        le = ref[k].run_seq(*data[k], batches[k])
        _assert_same_round("lstm", ref[k].model, group.trainers[k].model, le, lg[k])
    with pytest.raises(ForgetfulError, match="same number of steps"):
        group.run_seq(data, [batches[0], batches[1][:3]])


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_candidates_trained_together_each_equal_their_own_eager_round(arch: str) -> None:
    """What the adaptive rule does each round: copies of one start state trained on different
    survivor sets (different sizes and lengths) under fixed steps, together in one compiled call
    per chunk; each equals its own train_round on the eager loop (same minibatches, losses and
    weights to 1e-4). The step count leaves a partly used last chunk."""
    rng = np.random.default_rng(5)
    torch.manual_seed(5)
    spec = EstimatorSpec(arch, D, F)
    start = build(spec)
    x, c, m = _trajectories(rng, 30)
    pool = [Example(x[i, :int(m[i].sum())], c[i]) for i in range(30)]
    trains = [pool[:30], pool[4:20], pool[10:19]]  # survivors of three alphas, with the usual nesting
    vals = [pool[:3], [], pool[1:2]]
    cfg = TrainConfig(batch_size=2 if spec.recurrent else 64, steps=21 if spec.recurrent else 75, val_fraction=0.0,
                      protocol="fixed-steps", backend="auto")
    together = [copy.deepcopy(start) for _ in trains]
    reps = train_rounds_together(together, spec.recurrent, trains, vals, cfg, round_seed=11)
    assert {r.backend for r in reps} == {"jax-group"}
    eager_cfg = TrainConfig(**{**cfg.__dict__, "backend": "eager"})
    for k, (train, val) in enumerate(zip(trains, vals)):
        alone = copy.deepcopy(start)
        ref = train_round(alone, spec.recurrent, train, val, eager_cfg, round_seed=11)
        assert ref.backend == "eager" and reps[k].gradient_steps == ref.gradient_steps == cfg.steps
        assert reps[k].samples_processed == ref.samples_processed
        assert reps[k].train_loss == pytest.approx(ref.train_loss, rel=1e-4)
        assert (reps[k].val_loss is None) == (ref.val_loss is None)
        if ref.val_loss is not None:
            assert reps[k].val_loss == pytest.approx(ref.val_loss, rel=1e-4)
        for (name, pe), pt in zip(alone.named_parameters(), together[k].parameters()):
            assert _rel(pt.detach(), pe.detach()) < 1e-4, (arch, k, name)
    # early stopping takes a different number of steps per model: each is trained on its own
    es = TrainConfig.for_arch(arch, max_epochs=2, min_epochs=1)
    one_by_one = train_rounds_together([copy.deepcopy(start) for _ in trains[:2]], spec.recurrent, trains[:2],
                                       vals[:2], es, round_seed=11)
    assert [r.epochs for r in one_by_one] == [2, 2] and {r.backend for r in one_by_one} == {"jax"}


def test_make_trainer_backends_and_refusals() -> None:
    model = build(EstimatorSpec("mlp-wide", D, F))
    assert make_trainer(model, False).backend == "jax"
    assert make_trainer(model, False, backend="eager").backend == "eager"
    with pytest.raises(ForgetfulError, match="'nope'"):
        make_trainer(model, False, backend="nope")
    odd = torch.nn.Module()
    odd.net = torch.nn.Sequential(torch.nn.Linear(D, 4), torch.nn.Tanh(), torch.nn.Linear(4, F))
    with pytest.raises(ForgetfulError, match="Tanh"):
        FastTrainer(odd, False)
    with pytest.raises(ForgetfulError, match="empty minibatch"):
        FastTrainer(model, False).run_mlp(np.zeros((4, D), np.float32), np.zeros((4, F), np.float32), [[0, 1], []])


def test_without_jax_the_eager_loop_is_used(monkeypatch) -> None:
    import forgetful.estimator.fused as fused

    monkeypatch.setattr(fused, "_JAX", False)  # as if the import had failed
    model = build(EstimatorSpec("gru", D, F))
    assert not fused.jax_available()
    assert make_trainer(model, True).backend == "eager"
    with pytest.raises(ForgetfulError, match="needs jax"):
        FastTrainer(model, True)
