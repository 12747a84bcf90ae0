"""Routing designs (``KDPConfig.router_input``): token, scene, token+scene, task.

Every design against its reference loop (values and gradients), the losses on per-sample routing,
the C kernel against the module for every design the kernel runs (one denoiser call per step and
whole sampling loops), the fallback of the task design to the module path, the task strings at
inference (missing / unknown: a clear error), training (the loss falls on a tiny batch, the
routers get gradients), routing capture, and the shipped checkpoint's actions unchanged.
"""

from __future__ import annotations

import os

from pathlib import Path

import pytest
import torch

from kdp_lerobot import spec
from kdp_lerobot.policy import KDPConfig, native
from kdp_lerobot.policy.configuration_kdp import ROUTER_INPUTS, driving_features
from kdp_lerobot.policy.modeling_kdp import KDPPolicy, routing_terms
from kdp_lerobot.policy.moe import RouterOutput, SparseMoE, balance_loss, mutual_information, selection_entropy

KERNEL_DESIGNS = ("token", "scene", "token+scene")
TASKS = [spec.TASKS[s] for s in spec.SCENARIOS]
_DISABLED = os.environ.get("KDP_NATIVE", "1").strip().lower() in ("0", "false", "no", "off")
needs_kernel = pytest.mark.skipif(native._compiler() is None or _DISABLED,
                                  reason="no C compiler (or KDP_NATIVE=0): the kernel cannot be built")


def make_policy(seed: int = 0, perturb: float = 0.05, **kwargs) -> KDPPolicy:
    torch.manual_seed(seed)
    kwargs.setdefault("preset", "custom")
    kwargs.setdefault("n_emb", 64)
    kwargs.setdefault("n_head", 2)
    kwargs.setdefault("n_layer", 2)
    policy = KDPPolicy(KDPConfig(device="cpu", **driving_features(), **kwargs)).eval()
    if perturb:
        with torch.no_grad():  # non-trivial weights everywhere (biases, LayerNorm affine, routers)
            for p in policy.parameters():
                p.add_(torch.randn_like(p) * perturb)
    return policy


def obs_batch(b: int, seed: int = 0, task: list[str] | None = None) -> dict:
    g = torch.Generator().manual_seed(seed)
    batch = {"observation.state": torch.randn(b, 24, generator=g),
             "observation.environment_state": torch.rand(b, 240, generator=g) * 2 - 1}
    if task is not None:
        batch["task"] = task
    return batch


def training_batch(cfg: KDPConfig, b: int = 6, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    index = torch.arange(b) % 3
    return {
        "observation.state": torch.randn(b, cfg.n_obs_steps, 24, generator=g),
        "observation.environment_state": torch.rand(b, cfg.n_obs_steps, 240, generator=g) * 2 - 1,
        "action": torch.rand(b, cfg.horizon, 2, generator=g) * 2 - 1,
        "task_index": index,
        "task": [TASKS[i] for i in index.tolist()],
    }


# -------------------------------------------------------------------------------------------------
# The shipped checkpoint: its config has no router_input; it loads as "token" and acts as before.
# -------------------------------------------------------------------------------------------------
#: sample_actions(...)[:, :3] of the shipped checkpoint for the observation/noise below (DDPM-100,
#: scheduler draws from Generator().manual_seed(99)), computed with the code before routing designs
#: existed (commit e1f21c5), native and module backends (they agreed to 1.2e-7).
SHIPPED_FINGERPRINT = torch.tensor([
    [[-0.29485157, 0.66779584], [-0.30215105, 0.52081376], [-0.29619130, 0.54327613]],
    [[-0.06279097, -0.96548116], [-0.28653118, 0.07864717], [-0.33253810, 0.18712322]],
])
#: capture_routing's weights of layer 0, sample 0 for the same decision (same commit, native backend).
SHIPPED_ROUTING = torch.tensor([0.08020255, 0.13384654, 0.12583148, 0.14136454, 0.17460676, 0.15846108,
                                0.09690789, 0.08877915])


#: KDP-small v2, the checkpoint shipped before the routing designs existed (token routing; its
#: config.json has no router_input field). Kept in checkpoints/ as the DAgger round-1 driver.
V2_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "kdp_small_v2"


@pytest.mark.parametrize("backend", ["native", "module"])
def test_v2_checkpoint_actions_unchanged(backend):
    shipped_checkpoint = V2_CHECKPOINT
    if backend == "native" and not native.available():
        pytest.skip("the kernel is not available here")
    policy = KDPPolicy.from_pretrained(str(shipped_checkpoint)).eval()
    cfg = policy.config
    assert "router_input" not in (shipped_checkpoint / "config.json").read_text()
    assert cfg.router_input == "token" and cfg.task_names is None
    g = torch.Generator().manual_seed(1234)
    obs = torch.rand(2, cfg.n_obs_steps, cfg.observation_dim, generator=g) * 2 - 1
    noise = torch.randn(2, cfg.horizon, 2, generator=g)
    policy.model.inference.preference = backend
    try:
        with policy.capture_routing() as rec:
            actions = policy.model.sample_actions(obs, noise=noise, generator=torch.Generator().manual_seed(99),
                                                  recorder=policy._recorder)
        torch.testing.assert_close(actions[:, :3], SHIPPED_FINGERPRINT, atol=1e-6, rtol=0)
        torch.testing.assert_close(rec.stack()[0, 0, 0], SHIPPED_ROUTING, atol=1e-5, rtol=0)
    finally:
        policy.model.inference.preference = "auto"


# -------------------------------------------------------------------------------------------------
# Config.
# -------------------------------------------------------------------------------------------------
def test_config_router_input_defaults_and_validation():
    cfg = KDPConfig(device="cpu", **driving_features())
    assert cfg.router_input == "scene" and cfg.task_names is None and cfg.n_categories == 0  # the shipped design
    assert KDPConfig(device="cpu", use_moe=False, **driving_features()).router_input == "token"  # no router
    assert ROUTER_INPUTS == ("token", "scene", "token+scene", "task")
    task = KDPConfig(device="cpu", router_input="task", **driving_features())
    assert task.task_names == TASKS and task.n_categories == 3  # spec.TASKS in spec.SCENARIOS order
    own = KDPConfig(device="cpu", router_input="task", task_names=["a", "b"], **driving_features())
    assert own.n_categories == 2
    for kwargs, message in [
        ({"router_input": "obs"}, r"router_input must be one of \['token', 'scene', 'token\+scene', 'task'\]\. "
                                  r"Got 'obs'"),
        ({"router_input": "scene", "use_moe": False}, r"router_input='scene' needs use_moe=True"),
        ({"task_names": ["a"]}, r"task_names is only used with router_input='task'"),
        ({"router_input": "task", "task_names": ["a", "a"]}, r"non-empty list of distinct task strings"),
        ({"router_input": "task", "task_names": []}, r"non-empty list of distinct task strings"),
    ]:
        with pytest.raises(ValueError, match=message):
            KDPConfig(device="cpu", **driving_features(), **kwargs)


def test_category_indices():
    cfg = KDPConfig(device="cpu", router_input="task", **driving_features())
    assert cfg.category_indices({"task": [TASKS[2], TASKS[0]]}, 2).tolist() == [2, 0]
    assert cfg.category_indices({"task": TASKS[1]}, 3).tolist() == [1, 1, 1]  # one string for the batch
    assert cfg.category_indices({"task_index": torch.tensor([0, 2])}, 2).tolist() == [0, 2]
    assert cfg.category_indices({"task": [TASKS[1]], "task_index": torch.tensor([0])}, 1).tolist() == [1]
    with pytest.raises(ValueError, match=r"routes by the sample's task, which the batch lacks: pass batch\['task'\]"):
        cfg.category_indices({}, 2)
    with pytest.raises(ValueError, match=r"unknown task 'fly to the moon'; this policy knows the tasks"):
        cfg.category_indices({"task": ["fly to the moon", TASKS[0]]}, 2)
    with pytest.raises(ValueError, match=r"task_index \[3\] outside the 3 categories"):
        cfg.category_indices({"task_index": torch.tensor([3])}, 1)
    with pytest.raises(ValueError, match="3 task strings for 2 samples"):
        cfg.category_indices({"task": TASKS}, 2)
    scene = KDPConfig(device="cpu", **driving_features())
    assert scene.category_indices({}, 2) is None  # the other designs never need the task


# -------------------------------------------------------------------------------------------------
# The MoE layer of each design against its reference loop.
# -------------------------------------------------------------------------------------------------
def _moe(router_input: str, d: int = 32, n: int = 8, k: int = 2, seed: int = 0, shared: int = 0) -> SparseMoE:
    torch.manual_seed(seed)
    moe = SparseMoE(d, 2 * d, n, k, router_input=router_input, n_categories=3, shared_hidden=shared)
    with torch.no_grad():
        for p in moe.parameters():
            p.normal_(0, 0.3)
    return moe


@pytest.mark.parametrize("shared", [0, 48], ids=["routed", "shared_expert"])
@pytest.mark.parametrize("router_input", ROUTER_INPUTS)
def test_moe_design_matches_reference(router_input, shared):
    moe = _moe(router_input, shared=shared)
    x = torch.randn(3, 8, 32, requires_grad=True)
    scene = torch.randn(3, 32, requires_grad=True)
    category = torch.tensor([2, 0, 2])
    y, routing = moe(x, scene, category)
    ref = moe.forward_reference(x, scene, category)
    torch.testing.assert_close(y, ref, atol=1e-5, rtol=1e-5)
    lead = (3,) if router_input == "scene" else (3, 8)
    assert routing.probs.shape == (*lead, 8) and routing.topk_idx.shape == (*lead, 2)
    g = torch.randn_like(y)
    inputs = [x, *moe.parameters()] + ([scene] if router_input in ("scene", "token+scene") else [])
    grads = torch.autograd.grad((y * g).sum(), inputs)
    ref_grads = torch.autograd.grad((ref * g).sum(), inputs)
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_scene_routing_runs_only_each_samples_experts():
    """Per sample: its k experts, on all its tokens; one sample touches only k experts' weights."""
    moe = _moe("scene")
    x, scene = torch.randn(1, 8, 32), torch.randn(1, 32)
    used = []
    original = torch.addmm

    def counting(bias, a, w, *args, **kwargs):
        used.append((w.data_ptr(), a.shape[0]))
        return original(bias, a, w, *args, **kwargs)

    torch.addmm = counting
    try:
        _, routing = moe(x, scene)
    finally:
        torch.addmm = original
    assert len(used) == 2 * moe.top_k  # two matmuls per chosen expert, nothing else
    assert all(rows == 8 for _, rows in used)  # each chosen expert runs on all 8 tokens
    assert routing.topk_idx.shape == (1, 2)


def test_losses_on_per_sample_routing_equal_the_routing_repeated_over_tokens():
    """Scene routing gives one router output per sample; every sample has H tokens, so balance, MI and
    selection entropy equal those of the same routing repeated over the H tokens (same weighting)."""
    torch.manual_seed(0)
    b, h, n = 7, 8, 8
    probs = torch.rand(b, n).softmax(-1)
    w, idx = probs.topk(2, dim=-1)
    per_sample = RouterOutput(probs, idx, w / w.sum(-1, keepdim=True))
    repeated = RouterOutput(probs[:, None].expand(b, h, n), idx[:, None].expand(b, h, 2),
                            per_sample.topk_weight[:, None].expand(b, h, 2))
    knowledge = torch.tensor([0, 1, 2, 0, 0, 1, 2])
    assert float(balance_loss(per_sample)) == pytest.approx(float(balance_loss(repeated)), abs=1e-6)
    assert float(mutual_information(per_sample, knowledge)) == pytest.approx(
        float(mutual_information(repeated, knowledge)), abs=1e-6)
    assert float(selection_entropy(per_sample)) == pytest.approx(float(selection_entropy(repeated)), abs=1e-6)
    assert float(mutual_information(per_sample, knowledge)) > 0


# -------------------------------------------------------------------------------------------------
# The C kernel against the module, for every design it runs.
# -------------------------------------------------------------------------------------------------
KERNEL_VARIANTS = [{}, {"n_head": 4, "n_experts": 4, "top_k": 1}, {"n_emb": 48, "n_head": 3, "expert_hidden_dim": 72},
                   {"n_obs_steps": 3, "horizon": 12}]


@needs_kernel
@pytest.mark.parametrize("router_input", KERNEL_DESIGNS)
@pytest.mark.parametrize("variant", KERNEL_VARIANTS, ids=lambda v: ",".join(f"{k}={x}" for k, x in v.items()) or "default")
@pytest.mark.parametrize("batch", [1, 3])
def test_kernel_matches_module_for_design(router_input, variant, batch):
    policy = make_policy(router_input=router_input, **variant)
    cfg, model = policy.config, policy.model
    net = model.denoiser
    obs = torch.randn(batch, cfg.n_obs_steps, cfg.observation_dim)
    coef = model.coefficients()
    assert model.inference.choose(obs) is model.inference.native
    native_dec = model.inference.native.prepare(obs, coef, capture=True)
    module_dec = model.inference.module.prepare(obs, coef, capture=True)
    for i in (0, 41, coef.num_steps - 1):
        x = torch.randn(batch, cfg.horizon, 2)
        with torch.no_grad():
            truth, _ = net(x, torch.full((batch,), coef.timesteps[i]), obs)
        torch.testing.assert_close(native_dec.denoise(x, i), truth, atol=1e-5, rtol=1e-4)
        module_dec.denoise(x, i)
    torch.testing.assert_close(native_dec.routing_sums[0], module_dec.routing_sums[0], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(native_dec.routing_sums[1], module_dec.routing_sums[1])
    if router_input == "scene":  # routed once per sample: every token of a sample has the same experts
        sel = native_dec.routing_sums[1].view(cfg.n_layer, batch, cfg.horizon, cfg.n_experts)
        assert torch.equal(sel, sel[:, :, :1].expand_as(sel))
        assert ((sel > 0).sum(-1) == cfg.top_k).all()


@needs_kernel
@pytest.mark.parametrize("router_input", KERNEL_DESIGNS)
@pytest.mark.parametrize(("scheduler", "steps"), [("DDPM", None), ("DDIM", 10)])
def test_kernel_sampling_matches_reference_for_design(router_input, scheduler, steps):
    policy = make_policy(router_input=router_input, noise_scheduler_type=scheduler, num_inference_steps=steps)
    obs, noise = torch.randn(2, 2, policy.config.observation_dim), torch.randn(2, 8, 2)
    model = policy.model
    assert model.inference.choose(obs) is model.inference.native
    fast = model.sample_actions(obs, noise=noise, generator=torch.Generator().manual_seed(5))
    ref = model.sample_actions_reference(obs, noise, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(fast, ref, atol=1e-4, rtol=1e-4)
    model.inference.preference = "module"
    try:
        module = model.sample_actions(obs, noise=noise, generator=torch.Generator().manual_seed(5))
    finally:
        model.inference.preference = "auto"
    torch.testing.assert_close(fast, module, atol=1e-4, rtol=1e-4)


@needs_kernel
def test_kernel_scene_logits_are_checked():
    policy = make_policy(router_input="scene", noise_scheduler_type="DDIM", num_inference_steps=3)
    cfg, model = policy.config, policy.model
    dec = model.inference.native.prepare(torch.randn(2, 2, cfg.observation_dim), model.coefficients())
    assert dec.scene_logits.shape == (cfg.n_layer, 2, cfg.n_experts)
    x = torch.randn(2, cfg.horizon, 2)
    with pytest.raises(ValueError, match=r"needs scene_logits of shape \(2, 2, 8\)"):
        dec.kernel.denoise(dec.obs_tok, dec.time_tok[0], x)
    with pytest.raises(ValueError, match=r"scene_logits must be a contiguous CPU float32 tensor of shape \(2, 2, 8\)"):
        dec.kernel.denoise(dec.obs_tok, dec.time_tok[0], x, scene_logits=dec.scene_logits[:, :1].contiguous())
    token = make_policy(router_input="token", noise_scheduler_type="DDIM", num_inference_steps=3)
    tdec = token.model.inference.native.prepare(torch.randn(2, 2, cfg.observation_dim), token.model.coefficients())
    assert tdec.scene_logits is None
    with pytest.raises(ValueError, match="routers read no scene"):
        tdec.kernel.denoise(tdec.obs_tok, tdec.time_tok[0], x, scene_logits=dec.scene_logits)


# -------------------------------------------------------------------------------------------------
# The task design: module path, task strings at inference.
# -------------------------------------------------------------------------------------------------
def test_task_design_runs_on_the_module_with_the_task_string():
    policy = make_policy(router_input="task", noise_scheduler_type="DDIM", num_inference_steps=4, perturb=0.3)
    cfg, model = policy.config, policy.model
    assert not native.supports_config(cfg)
    obs = torch.randn(2, cfg.n_obs_steps, cfg.observation_dim)
    assert model.inference.choose(obs) is model.inference.module  # the fallback, by supports_config
    model.inference.preference = "native"
    try:
        with pytest.raises(RuntimeError, match="native backend cannot run this call"):
            model.inference.choose(obs)
    finally:
        model.inference.preference = "auto"

    def act(task):
        policy.reset()
        torch.manual_seed(3)
        return policy.select_action(obs_batch(2, task=task))

    a = act([TASKS[0], TASKS[1]])
    assert a.shape == (2, 2) and torch.isfinite(a).all()
    torch.testing.assert_close(act([TASKS[0], TASKS[1]]), a)
    assert not torch.allclose(act([TASKS[2], TASKS[2]]), a)  # another category: another router
    # The category equals passing the index, and the module's reference loop.
    noise = torch.randn(2, cfg.horizon, 2)
    obs_dict = {"observation.state": obs[..., :24], "observation.environment_state": obs[..., 24:]}
    by_string = model.generate_actions({**obs_dict, "task": [TASKS[1], TASKS[2]]}, noise=noise)
    by_index = model.generate_actions({**obs_dict, "task_index": torch.tensor([1, 2])}, noise=noise)
    torch.testing.assert_close(by_string, by_index)
    ref = model.sample_actions_reference(obs, noise, category=torch.tensor([1, 2]))
    torch.testing.assert_close(by_string, ref[:, cfg.n_obs_steps - 1 : cfg.n_obs_steps], atol=1e-5, rtol=1e-4)
    with pytest.raises(ValueError, match=r"which the batch lacks: pass batch\['task'\]"):
        act(None)
    with pytest.raises(ValueError, match="unknown task 'park the car'"):
        act(["park the car", TASKS[0]])


def test_task_design_saves_its_task_names(tmp_path):
    policy = make_policy(router_input="task", task_names=["left", "right"], noise_scheduler_type="DDIM",
                         num_inference_steps=3)
    policy.save_pretrained(tmp_path)
    loaded = KDPPolicy.from_pretrained(str(tmp_path)).eval()
    assert loaded.config.router_input == "task" and loaded.config.task_names == ["left", "right"]
    batch = obs_batch(1, task=["right"])

    def act(p):
        p.reset()
        torch.manual_seed(0)
        return p.select_action(dict(batch))

    torch.testing.assert_close(act(loaded), act(policy))


# -------------------------------------------------------------------------------------------------
# Training: every design's forward/backward; routing capture for every design.
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("router_input", ROUTER_INPUTS)
def test_training_works_for_design(router_input):
    policy = make_policy(router_input=router_input, perturb=0.0, n_emb=32, n_layer=2, p_drop_attn=0.0)
    policy.train()
    cfg = policy.config
    batch = training_batch(cfg, b=6)
    # The routers get gradients from the routing terms and from the denoising loss (through the gates).
    _, routing = policy.model.denoiser(
        batch["action"], torch.randint(0, 100, (6,)),
        torch.cat([batch["observation.state"], batch["observation.environment_state"]], -1),
        cfg.category_indices(batch, 6))
    names = {"token": ["router"], "scene": ["router"], "token+scene": ["router", "scene_router"],
             "task": ["task_router"]}[router_input]
    routers = [getattr(layer.ffn, n) for layer in policy.model.denoiser.layers for n in names]
    routers = [r.weight if isinstance(r, torch.nn.Linear) else r for r in routers]
    terms = routing_terms(routing, batch["task_index"])
    for term in ("balance_loss", "mi"):
        grads = torch.autograd.grad(terms[term], routers, retain_graph=True)
        assert all(torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads), term
    # an MI estimate: >= 0 up to float rounding (near 0 at the random init; -3e-10 seen on one CPU)
    assert float(terms["mi"].detach()) > -1e-6
    loss, metrics = policy.forward(batch)
    grads = torch.autograd.grad(loss, routers)
    assert all(g.abs().sum() > 0 for g in grads)
    for key in ("balance_loss", "mi", "selection_entropy", "expert_frac_max"):
        assert isinstance(metrics[key], float)
    # Overfit the tiny batch: the denoising loss falls.
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    torch.manual_seed(1)
    losses = []
    for _ in range(80):
        loss, metrics = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(metrics["denoise_loss"])
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.6 * first, (first, last)
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (6,)


@pytest.mark.parametrize("router_input", ROUTER_INPUTS)
def test_capture_routing_for_design(router_input):
    policy = make_policy(router_input=router_input, noise_scheduler_type="DDIM", num_inference_steps=3)
    cfg = policy.config
    task = [TASKS[0], TASKS[2]] if router_input == "task" else None

    def run(preference):
        policy.model.inference.preference = preference
        try:
            policy.reset()
            torch.manual_seed(0)
            with policy.capture_routing() as rec:
                for _ in range(2):
                    policy.select_action(obs_batch(2, task=task))
            return rec.stack(), rec.stack("selection")
        finally:
            policy.model.inference.preference = "auto"

    weights, selection = run("module")
    assert weights.shape == (2, 2, cfg.n_layer, cfg.n_experts)
    torch.testing.assert_close(weights.sum(-1), torch.ones(2, 2, cfg.n_layer))
    torch.testing.assert_close(selection.sum(-1), torch.full((2, 2, cfg.n_layer), float(cfg.top_k)))
    if router_input == "scene":  # one decision per sample: exactly k experts, selected by every pair
        assert ((selection == 1.0).sum(-1) == cfg.top_k).all() and ((selection > 0).sum(-1) == cfg.top_k).all()
    if native.supports_config(cfg) and native.available():
        w_native, s_native = run("native")
        torch.testing.assert_close(w_native, weights, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(s_native, selection)


@pytest.mark.parametrize("router_input", ROUTER_INPUTS)
def test_router_detach_keeps_routing_terms_off_the_shared_features(router_input):
    """router_detach: the MI and balance terms train the routers only; the outputs do not change."""
    outputs, shared_grads = {}, {}
    for detach in (False, True):
        policy = make_policy(router_input=router_input, router_detach=detach, n_emb=32, p_drop_attn=0.0)
        cfg = policy.config
        batch = training_batch(cfg, b=6)
        obs = torch.cat([batch["observation.state"], batch["observation.environment_state"]], -1)
        torch.manual_seed(3)
        pred, routing = policy.model.denoiser(batch["action"], torch.randint(0, 100, (6,)), obs,
                                              cfg.category_indices(batch, 6))
        terms = routing_terms(routing, batch["task_index"])
        aux = terms["balance_loss"] - terms["mi"]
        named = dict(policy.model.denoiser.named_parameters())
        routers = [p for n, p in named.items() if "router" in n]
        shared = [p for n, p in named.items() if "router" not in n and ".ffn." not in n]
        router_grads = torch.autograd.grad(aux, routers, retain_graph=True)
        assert all(g.abs().sum() > 0 for g in router_grads)
        grads = torch.autograd.grad(aux, shared, allow_unused=True)
        shared_grads[detach] = sum(float(g.abs().sum()) for g in grads if g is not None)
        outputs[detach] = pred.detach()
    torch.testing.assert_close(outputs[True], outputs[False], rtol=0, atol=0)
    assert shared_grads[False] > 0
    assert shared_grads[True] == 0


def test_router_detach_needs_moe():
    with pytest.raises(ValueError, match="router_detach=True needs use_moe=True"):
        KDPConfig(use_moe=False, router_detach=True, **driving_features())
