"""The LDM on mixed real-env batches: shapes, masks, causality, chunked loss, presets, masked argmax, checkpoints."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from test_model_rollouts import ENVS, make_batch, rollout

from ldm_core.model.checkpoint import CheckpointError, load_model, save_model
from ldm_core.model.ldm import LDM, STACK, masked_argmax
from ldm_core.model.presets import PRESETS, get_preset
from ldm_core.storage import open_store
from ldm_core.transition import MAX_ACT_DIMS


@pytest.fixture(scope="module")
def mixed_batch():
    """Vector, discrete, multi-discrete, tuple, Dict+image envs in one batch (different lengths)."""
    return make_batch([rollout(name, 12 - i, seed=i) for i, name in enumerate(ENVS)])


@pytest.fixture()
def model() -> LDM:
    torch.manual_seed(0)
    return LDM(get_preset("tiny"))


def test_shapes_on_a_mixed_batch(model: LDM, mixed_batch) -> None:
    b, t = mixed_batch.shape
    idx = model.transition_indices(mixed_batch)
    assert idx.shape == (b, t, STACK)
    hidden = model(mixed_batch)
    assert hidden.shape == (b, t, model.cfg.dim)
    assert model.logits(hidden).shape == (b, t, MAX_ACT_DIMS, model.cfg.tokenizer.n_bins)
    loss, metrics = model.loss(mixed_batch)
    assert torch.isfinite(loss)
    loss.backward()
    assert model.image.out.weight.grad.abs().sum() > 0  # the image env reached the CNN
    # every real action dim of every valid step is a target, nothing else
    expected = sum(int((mixed_batch.act_sizes[i] >= 0).sum()) * int(mixed_batch.valid[i].sum()) for i in range(b))
    assert int(metrics["targets"]) == expected == int(metrics["seq_targets"].sum())


def test_absent_dims_padding_and_first_step_use_the_padding_rows(model: LDM, mixed_batch) -> None:
    idx = model.transition_indices(mixed_batch)
    pad, rows = model.rows.pad, model.rows
    cart = list(ENVS).index("CartPole-v1")
    assert (idx[cart, :, 4:128] == pad).all()  # obs dims beyond CartPole's 4
    assert (idx[cart, :, 128 + 1 : 128 + 28] == pad).all()  # action dims beyond its 1
    assert (idx[cart, 0, 128 : 128 + 28] == pad).all() and idx[cart, 0, -2] == rows.no_prev and idx[cart, 0, -1] == pad
    assert (idx[cart, 1:, 128] != pad).all()
    assert float(model.table.weight[pad].detach().abs().sum()) == 0.0
    # values in absent dims never change the token
    other = dataclasses.replace(mixed_batch, obs=mixed_batch.obs.clone())
    other.obs[cart, :, 4:] = 123.0
    torch.testing.assert_close(model.embed(other), model.embed(mixed_batch), rtol=0, atol=0)


def test_categorical_and_continuous_inputs_use_separate_tables(model: LDM, mixed_batch) -> None:
    idx = model.transition_indices(mixed_batch)
    lake = list(ENVS).index("FrozenLake-v1")
    state = mixed_batch.obs[lake, :, 0].long()
    assert torch.equal(
        idx[lake, : mixed_batch.valid[lake].sum(), 0],
        (model.cfg.tokenizer.n_bins + state)[: mixed_batch.valid[lake].sum()],
    )


def test_causality(model: LDM) -> None:
    batch = make_batch([rollout("Pendulum-v1", 20, seed=3), rollout("MiniGrid-Dict-Image", 20, seed=4)])
    model.eval()
    base = model(batch)
    t0 = 11
    changed = make_batch([rollout("Pendulum-v1", 20, seed=3), rollout("MiniGrid-Dict-Image", 20, seed=4)])
    changed.obs[0, t0:, :3] += 0.7
    changed.obs[1, t0:, 0] = (changed.obs[1, t0:, 0] + 1) % 4  # MiniGrid direction
    changed.prev_action[0, t0:, 0] = -changed.prev_action[0, t0:, 0]
    changed.prev_reward[:, t0:] += 5.0
    changed.image[1, t0:] = 255 - changed.image[1, t0:]
    out = model(changed)
    torch.testing.assert_close(out[:, :t0], base[:, :t0], rtol=0, atol=0)
    assert (out[:, t0:] - base[:, t0:]).abs().amax(-1).min() > 1e-4


def _reference_loss(model: LDM, batch) -> torch.Tensor:
    """The loss written the naive way: all logits at once, masked, plain cross-entropy."""
    logits = model.logits(model(batch))  # (B, T, 28, n_bins)
    n_bins = logits.shape[-1]
    sizes = batch.act_sizes[:, None, :].expand(batch.target.shape)
    n_cls = torch.where(sizes > 0, sizes, n_bins)
    logits = logits.masked_fill(torch.arange(n_bins) >= n_cls[..., None], float("-inf"))
    target = model.encode_actions("target", batch.target, batch, batch.valid[..., None])
    keep = target >= 0
    return torch.nn.functional.cross_entropy(logits[keep], target[keep])


def test_chunked_loss_equals_the_naive_loss_and_gradients(mixed_batch) -> None:
    torch.manual_seed(1)
    ref = LDM(get_preset("tiny"))
    small = LDM(dataclasses.replace(ref.cfg, loss_chunk_logits=3000))  # one token per chunk
    small.load_state_dict(ref.state_dict())
    expected = _reference_loss(ref, mixed_batch)
    expected.backward()
    loss, metrics = small.loss(mixed_batch)
    torch.testing.assert_close(loss, expected)
    loss.backward()
    for (name, p1), p2 in zip(ref.named_parameters(), small.parameters()):
        if p1.grad is None:
            assert p2.grad is None or not p2.grad.any(), name
        else:
            torch.testing.assert_close(p2.grad, p1.grad, msg=name, atol=1e-6, rtol=1e-4)
    big_loss, big_metrics = ref.loss(mixed_batch)
    torch.testing.assert_close(big_loss, loss)
    assert torch.equal(big_metrics["seq_correct"], metrics["seq_correct"])
    with torch.no_grad():
        torch.testing.assert_close(small.loss(mixed_batch)[0], loss)


def test_loss_masks_categories_beyond_the_space(model: LDM) -> None:
    """A categorical target's loss only normalises over the env's n classes."""
    batch = make_batch([rollout("CartPole-v1", 8)])
    with torch.no_grad():
        model.decoder.weight.view(MAX_ACT_DIMS, -1, model.cfg.dim)[0, 2:] = 0.0
        model.decoder.weight.view(MAX_ACT_DIMS, -1, model.cfg.dim)[0, :2] = 0.0
    loss, _ = model.loss(batch)  # uniform over 2 classes, not 1024
    torch.testing.assert_close(loss, torch.log(torch.tensor(2.0)))


def test_masked_argmax_never_returns_an_invalid_action() -> None:
    torch.manual_seed(0)
    n_bins = 1024
    for _ in range(20):
        sizes = torch.randint(-1, 9, (64, MAX_ACT_DIMS))
        logits = torch.randn(64, MAX_ACT_DIMS, n_bins) * 10
        logits[..., 8:] += 100.0  # invalid classes look best
        logits[torch.rand(logits.shape) < 0.05] = float("nan")
        logits[torch.rand(logits.shape) < 0.05] = float("inf")
        logits[:3] = float("nan")  # all-NaN rows
        cls = masked_argmax(logits, sizes)
        limit = torch.where(sizes > 0, sizes, torch.where(sizes == 0, n_bins, 1))
        assert ((cls >= 0) & (cls < limit)).all()


def test_masked_argmax_keeps_continuous_dims_inside_their_bin_range() -> None:
    torch.manual_seed(1)
    n_bins = 1024
    sizes = torch.tensor([[0, 0, 3, -1]])
    first, last = torch.tensor([[200, 0, 0, 0]]), torch.tensor([[300, 1023, 0, 0]])
    for _ in range(20):
        logits = torch.randn(1, 4, n_bins) * 10
        logits[0, 0, :200] += 100.0  # out-of-Box bins look best
        cls = masked_argmax(logits, sizes, (first, last))
        assert 200 <= cls[0, 0] <= 300 and cls[0, 2] < 3 and cls[0, 3] == 0
    nan = torch.full((1, 4, n_bins), float("nan"))
    assert masked_argmax(nan, sizes, (first, last))[0].tolist() == [200, 0, 0, 0]


def test_checkpoints_saved_before_the_action_code_option_load_as_linear(model: LDM, tmp_path) -> None:
    """Format v1 (the config nested under "config", from before the action-code option) still loads."""
    save_model(model, tmp_path / "old")
    meta = open_store(str(tmp_path / "old")).get_json("config.json")
    config = {k: v for k, v in meta.items() if k not in ("format", "params")}
    del config["tokenizer"]["actions"]
    open_store(str(tmp_path / "old")).put_json("config.json", {"format": "ldm-model/v1", "config": config})
    assert load_model(tmp_path / "old").cfg.tokenizer.actions == "linear"


def test_presets_match_their_names() -> None:
    for name in PRESETS:
        with torch.device("meta"):
            m = LDM(get_preset(name))
        total = m.param_breakdown()["total"]
        if name != "tiny":
            target = float(name.rstrip("M")) * 1e6
            assert abs(total - target) <= 0.15 * target, (name, total)
        assert m.flops_per_transition() > 6 * m.matmul_params()
    cfg = get_preset("308M")
    assert (cfg.n_layer, cfg.n_head, cfg.dim, cfg.context) == (12, 12, 768, 2048)
    assert get_preset("tiny", context=64).context == 64
    with pytest.raises(KeyError, match="unknown model preset"):
        get_preset("1B")
    with pytest.raises(TypeError, match="n_layers"):
        get_preset("tiny", n_layers=3)


def test_weight_decay_only_on_matmul_weights(model: LDM) -> None:
    decay, rest = model.optimizer_groups(0.01)
    assert decay["weight_decay"] == 0.01 and rest["weight_decay"] == 0.0
    names = {id(p): n for n, p in model.named_parameters()}
    decayed = {names[id(p)] for p in decay["params"]}
    assert "decoder.weight" in decayed and "layers.0.attn.wqkv.weight" in decayed
    assert not decayed & {"table.weight", "token_bias", "norm.weight", "layers.0.attn_norm.weight"}
    assert len(decay["params"]) + len(rest["params"]) == len(list(model.parameters()))
    from ldm_core.specs.pretrain import PretrainJobSpec

    assert PretrainJobSpec(dataset="d").weightDecay == 0.01  # torch AdamW's default (docs/choices.md)


def test_paper_batch_is_each_presets_default() -> None:
    from ldm_core.specs.pretrain import PretrainJobSpec

    assert {p: PretrainJobSpec(dataset="d", preset=p).batchSize for p in PRESETS if p != "tiny"} == {
        "32M": 1024,
        "70M": 1024,
        "308M": 1024,
        "736M": 384,
    }  # paper l.364
    assert PretrainJobSpec(dataset="d", preset="736M", batchSize=64).batchSize == 64


def test_308m_parameter_count_is_the_documented_sum() -> None:
    """docs: 332.0M = backbone 84.95M + decoder 22.02M + 291,846 fused table rows × 768 + CNN + bias."""
    with torch.device("meta"):
        m = LDM(get_preset("308M"))
    p = m.param_breakdown()
    assert m.rows.total == 128 * 2048 + 28 * 1024 + 1024 + 6 == 291_846
    assert p["embedding_tables"] == 291_846 * 768
    assert round(p["backbone"] / 1e6, 2) == 84.95 and round(p["decoder"] / 1e6, 2) == 22.02
    assert round(p["total"] / 1e6, 1) == 332.0 and round(m.matmul_params() / 1e6, 1) == 107.0


def test_checkpoint_round_trip(model: LDM, mixed_batch, tmp_path) -> None:
    model.eval()
    save_model(model, tmp_path / "ckpt")
    loaded = load_model(tmp_path / "ckpt")
    assert loaded.cfg == model.cfg
    torch.testing.assert_close(loaded(mixed_batch), model(mixed_batch), rtol=0, atol=0)
    store = open_store(str(tmp_path / "store")).sub("models/m1")
    save_model(model, store)
    assert store.get_json("config.json")["tokenizer"] == {
        "mu": 100.0,
        "M": 256.0,
        "n_bins": 1024,
        "actions": "mu-law",
    }
    torch.testing.assert_close(load_model(store)(mixed_batch), model(mixed_batch), rtol=0, atol=0)
    with pytest.raises(CheckpointError, match="missing config.json"):
        load_model(tmp_path / "nothing-here")
    (tmp_path / "ckpt" / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="model.safetensors is missing"):
        load_model(tmp_path / "ckpt")


def test_cli_model_info_and_benches_run() -> None:
    import json

    from typer.testing import CliRunner

    from ldm_core.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["model", "info", "--preset", "308M", "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout.strip().splitlines()[-1])
    assert (info["n_layer"], info["n_head"], info["dim"], info["context"]) == (12, 12, 768, 2048)
    p = info["params"]
    assert p["total"] == p["embeddings"] + p["backbone"] + p["decoder"]
    assert info["flops_per_transition"]["train"] == 3 * info["flops_per_transition"]["forward"]
    assert runner.invoke(app, ["model", "info", "--preset", "9B"]).exit_code != 0
    res = runner.invoke(
        app, ["bench", "inference", "--preset", "tiny", "--context", "32", "--steps", "2", "--pairs", "3"]
    )
    assert res.exit_code == 0, res.output
    inf = json.loads(res.stdout.strip().splitlines()[-1])
    assert inf["kv_max_abs_diff"] < 1e-4
    paired = inf["kv_speedup_32_paired"]  # the headline is the median of the paired ratios, spread beside it
    assert paired["pairs"] == 3 and inf["kv_speedup_32"] == paired["median"] > 0
    assert paired["min"] <= paired["median"] <= paired["max"] and len(paired["loadavg_before"]) == 3
    res = runner.invoke(
        app, ["bench", "model", "--preset", "tiny", "--context", "32", "--pairs", "2", "--matmul-size", "256"]
    )
    assert res.exit_code == 0, res.output
    mfu = json.loads(res.stdout.strip().splitlines()[-1])
    assert mfu["cpu_model_flops_util"] == mfu["cpu_model_flops_util_paired"]["median"] > 0
    assert (mfu["gpu_mfu"] is None) == (not torch.cuda.is_available())
