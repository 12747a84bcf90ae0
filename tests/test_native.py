"""The C kernel (kdp_lerobot.policy.native, behind backends.NativeBackend) against the nn.Module.

The module is the truth: every layer variant (MoE / dense, activations, causal or not, head
counts, widths that are not multiples of the kernel's blocks), batches, whole sampling loops with
the same random draws against diffusers' loop, routing capture, the backend choice, the weight
layout (names and shapes checked, order free), argument checks before the C call, the fallback
with one warning, and the safe build cache.
"""

from __future__ import annotations

import logging
import os

import pytest
import torch

from kdp_lerobot.policy import KDPConfig
from kdp_lerobot.policy import native
from kdp_lerobot.policy.configuration_kdp import driving_features
from kdp_lerobot.policy.modeling_kdp import KDPPolicy
from kdp_lerobot.policy.sampling import schedule_coefficients

# Skipped only where the kernel cannot exist (no compiler, or disabled): where a compiler is found
# (CI installs one), a kernel that fails to build or load fails these tests instead of skipping them.
_DISABLED = os.environ.get("KDP_NATIVE", "1").strip().lower() in ("0", "false", "no", "off")
if os.environ.get("CI") and native._compiler() is None:  # CI installs one: never skip these there
    raise RuntimeError("CI without a C compiler: the kernel tests would be skipped (see scripts/install_system_deps.sh)")
pytestmark = pytest.mark.skipif(native._compiler() is None or _DISABLED,
                                reason="no C compiler (or KDP_NATIVE=0): the kernel cannot be built")


def test_kernel_builds_where_a_compiler_exists():
    assert native.available(), "a C compiler exists but the kernel did not build or load (see the warning)"


def make_policy(seed: int = 0, **kwargs) -> KDPPolicy:
    torch.manual_seed(seed)
    kwargs.setdefault("preset", "custom")
    kwargs.setdefault("n_emb", 64)
    kwargs.setdefault("n_head", 2)
    kwargs.setdefault("n_layer", 2)
    cfg = KDPConfig(device="cpu", **driving_features(kwargs.pop("lidar_doppler", False)), **kwargs)
    policy = KDPPolicy(cfg).eval()
    with torch.no_grad():  # non-trivial weights everywhere (biases and LayerNorm affine included)
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return policy


def with_backend(policy: KDPPolicy, preference: str, fn):
    inference = policy.model.inference
    try:
        inference.preference = preference
        return fn()
    finally:
        inference.preference = "auto"


VARIANTS = [
    {},  # the defaults: scene routing, ring encoder
    {"router_input": "token", "lidar_encoder": "linear"},  # token routing, linear map: the earlier defaults
    {"router_input": "token"},
    {"use_moe": False},
    {"ffn_activation": "gelu"},
    {"ffn_activation": "relu", "use_moe": False},
    {"causal_attn": False},
    {"n_head": 4, "n_experts": 4, "top_k": 1},
    {"n_emb": 48, "n_head": 3, "expert_hidden_dim": 72},  # widths that are not multiples of the blocks
    {"n_obs_steps": 3, "horizon": 12},
    {"use_moe": False, "horizon": 10},  # row counts that are not multiples of the 4-row blocks
    {"horizon": 6},
    {"router_input": "scene"},  # routing designs: tests/test_routing_designs.py has more
    {"router_input": "token+scene", "n_experts": 4, "top_k": 1},
    {"lidar_encoder": "ring"},  # the encoder runs in torch once per decision; the kernel reads its tokens
    {"lidar_encoder": "ring", "use_moe": False, "ring_channels": (4, 8)},
    {"lidar_encoder": "ring", "lidar_motion": True},  # the motion channel, also in torch
    {"lidar_doppler": True},  # the Doppler LiDAR's two rings (features, not a config field)
    {"lidar_doppler": True, "lidar_motion": True, "use_moe": False},
    {"shared_expert_hidden_dim": 128, "expert_hidden_dim": 64},  # a shared expert wider than the routed ones
    {"shared_expert_hidden_dim": 24, "router_input": "token"},  # ... and narrower
    {"shared_expert_hidden_dim": 40, "router_input": "token+scene", "n_experts": 4, "top_k": 1},
    {"decision_loss_weight": 0.5},  # the go-or-wait head: trained only
    {"decision_loss_weight": 0.5, "decision_conditioning": True},  # its start embedding, added in torch
]


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: ",".join(f"{k}={x}" for k, x in v.items()) or "default")
@pytest.mark.parametrize("batch", [1, 3])
def test_kernel_step_matches_module(variant, batch):
    policy = make_policy(**variant)
    cfg, model = policy.config, policy.model
    net = model.denoiser
    obs = torch.randn(batch, cfg.n_obs_steps, cfg.observation_dim)
    coef = model.coefficients()
    steps = (0, 41, coef.num_steps - 1)
    native_dec = model.inference.native.prepare(obs, coef, capture=True)
    module_dec = model.inference.module.prepare(obs, coef, capture=True)
    for i in steps:
        x = torch.randn(batch, cfg.horizon, 2)
        with torch.no_grad():
            truth, _ = net(x, torch.full((batch,), coef.timesteps[i]), obs)  # the module's forward
        torch.testing.assert_close(native_dec.denoise(x, i), truth, atol=1e-5, rtol=1e-4)
        module_dec.denoise(x, i)
    if cfg.use_moe:  # routing capture: the same per-token sums of top-k weights and selections
        torch.testing.assert_close(native_dec.routing_sums[0], module_dec.routing_sums[0], atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(native_dec.routing_sums[1], module_dec.routing_sums[1])


@pytest.mark.parametrize(
    ("scheduler", "steps", "prediction_type", "clip_sample", "eta"),
    [("DDPM", None, "epsilon", True, 0.0), ("DDIM", 10, "epsilon", True, 0.0), ("DDPM", 20, "sample", True, 0.0),
     ("DDIM", 10, "sample", True, 0.0), ("DDPM", 20, "epsilon", False, 0.0), ("DDIM", 10, "epsilon", True, 0.5),
     ("DDIM", 10, "sample", True, 1.0)],
)
def test_kernel_sampling_matches_reference(scheduler, steps, prediction_type, clip_sample, eta):
    """The whole loop in one C call: same result as the module with diffusers' loop, same random draws."""
    policy = make_policy(noise_scheduler_type=scheduler, num_inference_steps=steps, prediction_type=prediction_type,
                         clip_sample=clip_sample, ddim_eta=eta)
    obs = torch.randn(2, 2, policy.config.observation_dim)
    noise = torch.randn(2, 8, 2)
    assert policy.model.inference.choose(obs) is policy.model.inference.native
    fast = policy.model.sample_actions(obs, noise=noise, generator=torch.Generator().manual_seed(5))
    ref = policy.model.sample_actions_reference(obs, noise, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(fast, ref, atol=1e-4, rtol=1e-4)
    module = with_backend(policy, "module", lambda: policy.model.sample_actions(
        obs, noise=noise, generator=torch.Generator().manual_seed(5)))
    torch.testing.assert_close(fast, module, atol=1e-4, rtol=1e-4)


def test_wrong_inputs_are_rejected_before_the_c_call():
    policy = make_policy(noise_scheduler_type="DDIM", num_inference_steps=3)
    cfg, model = policy.config, policy.model
    coef = model.coefficients()
    dec = model.inference.native.prepare(torch.randn(2, cfg.n_obs_steps, cfg.observation_dim), coef)
    with pytest.raises(ValueError, match=r"sample must be a contiguous CPU float32 tensor of shape \(2, 8, 2\)"):
        dec.denoise(torch.randn(3, cfg.horizon, 2), 0)  # another batch size: would overrun the buffers
    with pytest.raises(ValueError, match="noise must have shape"):
        dec.sample(coef, torch.randn(2, cfg.horizon + 1, 2))
    with pytest.raises(IndexError):
        dec.denoise(torch.randn(2, cfg.horizon, 2), 3)
    with pytest.raises(ValueError, match="coefficients for timesteps"):
        dec.sample(schedule_coefficients(model.noise_scheduler, 4), torch.randn(2, cfg.horizon, 2))
    kernel = dec.kernel  # the binding itself checks dtype, shape and contiguity of every argument
    x = torch.randn(2, cfg.horizon, 2)
    with pytest.raises(ValueError, match="obs_tok must be .* got torch.float64"):
        kernel.denoise(dec.obs_tok.double(), dec.time_tok[0], x)
    with pytest.raises(ValueError, match=r"sample .*\(not contiguous\)"):
        kernel.denoise(dec.obs_tok, dec.time_tok[0], torch.randn(2, 2, cfg.horizon).transpose(1, 2))
    with pytest.raises(ValueError, match="time_tok must be"):
        kernel.denoise(dec.obs_tok, dec.time_tok, x)
    out = dec.denoise(torch.randn(2, cfg.horizon, 2, dtype=torch.float64).transpose(0, 1).contiguous().transpose(0, 1), 0)
    assert out.shape == (2, cfg.horizon, 2) and out.dtype == torch.float32  # non-contiguous float64 is converted


def test_backend_choice(monkeypatch):
    policy = make_policy()
    cfg, inference = policy.config, policy.model.inference
    obs = lambda b: torch.randn(b, cfg.n_obs_steps, cfg.observation_dim)  # noqa: E731
    assert inference.choose(obs(1)) is inference.native
    b = native.MAX_TOKENS // cfg.horizon
    assert inference.choose(obs(b)) is inference.native
    assert inference.choose(obs(b + 1)) is inference.module  # large batches: the module's batched matmuls
    assert inference.choose(obs(1).double()) is inference.module
    inference.preference = "module"
    assert inference.choose(obs(1)) is inference.module
    inference.preference = "native"
    with pytest.raises(RuntimeError, match="native backend cannot run this call"):
        inference.choose(obs(b + 1))
    inference.preference = "fastest"
    with pytest.raises(ValueError, match="preference must be"):
        inference.choose(obs(1))
    inference.preference = "auto"
    gelu = make_policy(ffn_activation="gelu")  # a layer option the kernel lacks: the module runs it
    monkeypatch.setattr(native, "ACTIVATIONS", ("silu", "relu"))
    assert gelu.model.inference.choose(obs(1)) is gelu.model.inference.module
    task = make_policy(router_input="task")  # a routing design the kernel lacks: the module runs it
    assert not native.supports_config(task.config)
    assert task.model.inference.choose(obs(1)) is task.model.inference.module


def test_kernel_follows_parameter_updates():
    policy = make_policy(noise_scheduler_type="DDIM", num_inference_steps=4)
    obs, noise = torch.randn(2, 2, policy.config.observation_dim), torch.randn(2, 8, 2)
    before = policy.model.sample_actions(obs, noise=noise)
    with torch.no_grad():
        policy.model.denoiser.layers[1].ffn.w2.mul_(3.0)  # in place, as an optimizer step does
    after = policy.model.sample_actions(obs, noise=noise)
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, policy.model.sample_actions_reference(obs, noise), atol=1e-4, rtol=1e-4)


def test_time_memory_is_cached_per_schedule_and_follows_parameter_updates():
    """The time tokens' cross-attention keys/values are computed once per schedule and reused by every
    decision; a change to the weights they come from must reach the next decision."""
    policy = make_policy(noise_scheduler_type="DDIM", num_inference_steps=4)
    obs, noise = torch.randn(2, 2, policy.config.observation_dim), torch.randn(2, 8, 2)
    native_backend = policy.model.inference.native
    first = policy.model.sample_actions(obs, noise=noise)
    (cached,) = native_backend._time.values()
    torch.testing.assert_close(policy.model.sample_actions(obs, noise=noise), first)
    (again,) = native_backend._time.values()
    assert again is cached  # reused, not recomputed
    with torch.no_grad():
        policy.model.denoiser.layers[0].cross_attn.kv.bias.add_(0.5)  # only the memory keys/values move
    after = policy.model.sample_actions(obs, noise=noise)
    assert not torch.allclose(after, first)
    torch.testing.assert_close(after, policy.model.sample_actions_reference(obs, noise), atol=1e-4, rtol=1e-4)
    kernel = next(iter(native_backend._kernels.values()))
    with pytest.raises(ValueError, match=r"time_tok must be \[steps, "):
        kernel.time_memory(cached[0][0])


def test_policy_with_a_bound_kernel_can_be_copied():
    import copy

    policy = make_policy(noise_scheduler_type="DDIM", num_inference_steps=4)
    obs, noise = torch.randn(2, 2, policy.config.observation_dim), torch.randn(2, 8, 2)
    before = policy.model.sample_actions(obs, noise=noise)  # binds a kernel (ctypes pointer tables)
    twin = copy.deepcopy(policy)
    assert twin.model.inference.native.net is twin.model.denoiser
    torch.testing.assert_close(twin.model.sample_actions(obs, noise=noise), before)
    with torch.no_grad():
        twin.model.denoiser.head.bias.add_(1.0)  # the copy's own weights, not the original's
    assert not torch.allclose(twin.model.sample_actions(obs, noise=noise), before)
    torch.testing.assert_close(policy.model.sample_actions(obs, noise=noise), before)


def test_capture_through_select_action_matches_module():
    policy = make_policy(noise_scheduler_type="DDIM", num_inference_steps=5)
    obs = {
        "observation.state": torch.randn(2, 24),
        "observation.environment_state": torch.rand(2, 240),
    }

    def run():
        policy.reset()
        torch.manual_seed(0)
        with policy.capture_routing() as rec:
            action = policy.select_action(obs)
        return action, rec.stack()

    a_native, w_native = with_backend(policy, "native", run)
    a_module, w_module = with_backend(policy, "module", run)
    torch.testing.assert_close(a_native, a_module, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(w_native, w_module, atol=1e-5, rtol=1e-4)


# The weight layout: one Python table; the kernel's enums are generated from it and checked by name.


def test_layout_is_generated_from_the_table():
    header = native.layout_header()
    for w in native.GLOBAL_WEIGHTS:
        assert f"G_{w.name.upper()}" in header
    for w in native.LAYER_WEIGHTS:
        assert f"L_{w.name.upper()}" in header
    assert native.library().kdp_layout().decode() == native.layout_string()


def test_library_of_another_layout_is_refused(monkeypatch):
    """A table permuted after the library was built: a clear error, never a wrong read."""
    lib = native.library()
    permuted = native.LAYER_WEIGHTS[1:] + native.LAYER_WEIGHTS[:1]
    monkeypatch.setattr(native, "LAYER_WEIGHTS", permuted)
    with pytest.raises(native.LayoutError, match=r"built for another weight layout: 'layer:ln1_w,ln1_b,.*' \(kernel\) "
                                                 r"vs 'layer:ln1_b,.*,ln1_w' \(table\)"):
        native.check_layout(lib)
    policy = make_policy()  # and at use: packing by this table for that library raises, never reads wrongly
    with pytest.raises(native.LayoutError, match="built for another weight layout"):
        policy.model.sample_actions(torch.randn(1, 2, policy.config.observation_dim))


def test_permuted_table_builds_a_kernel_that_still_matches(monkeypatch, tmp_path):
    """The C code indexes weights by generated names, so the table's order is free."""
    monkeypatch.setenv("KDP_LEROBOT_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "LAYER_WEIGHTS", tuple(reversed(native.LAYER_WEIGHTS)))
    monkeypatch.setattr(native, "GLOBAL_WEIGHTS", tuple(reversed(native.GLOBAL_WEIGHTS)))
    native.library.cache_clear()
    try:
        policy = make_policy(noise_scheduler_type="DDIM", num_inference_steps=4)
        obs, noise = torch.randn(2, 2, policy.config.observation_dim), torch.randn(2, 8, 2)
        assert policy.model.inference.choose(obs) is policy.model.inference.native
        torch.testing.assert_close(policy.model.sample_actions(obs, noise=noise),
                                   policy.model.sample_actions_reference(obs, noise), atol=1e-4, rtol=1e-4)
        assert len(list(tmp_path.glob("kdp_step-*.so"))) == 1  # its own build (the header is in the key)
    finally:
        monkeypatch.undo()
        native.library.cache_clear()


def test_weight_that_does_not_fit_its_entry_raises():
    policy = make_policy()
    net = policy.model.denoiser
    dims = native.dims_of(policy.config, 2, 1)
    with torch.no_grad():
        net.layers[1].ffn.b1 = torch.nn.Parameter(torch.zeros(policy.config.n_experts, 7))
    with pytest.raises(native.LayoutError, match=r"kernel weight 'b1' \(ffn.b1\) has shape \(8, 7\), the layout says "
                                                 r"\('N', 'hid'\) = \(8, 64\)"):
        native.pack(net, dims)
    missing = native.Weight("gate_t", "ffn.gate.weight", ("d", "N"), transpose=True)
    with pytest.raises(native.LayoutError, match="kernel weight 'gate_t': the module has no 'ffn.gate.weight'"):
        native._tensor(missing, net.layers[0], dims)


# The fallback: without the kernel the module runs, after one warning.


def test_disabled_or_unbuildable_kernel_falls_back(monkeypatch, tmp_path, caplog):
    policy = make_policy(noise_scheduler_type="DDIM", num_inference_steps=3)
    obs = torch.randn(1, 2, policy.config.observation_dim)
    noise = torch.randn(1, 8, 2)
    expected = policy.model.sample_actions(obs, noise=noise)
    try:
        native.library.cache_clear()
        monkeypatch.setenv("KDP_NATIVE", "0")
        with caplog.at_level(logging.WARNING, logger=native.__name__):
            for _ in range(3):  # one warning, not one per decision
                torch.testing.assert_close(policy.model.sample_actions(obs, noise=noise), expected, atol=1e-5,
                                           rtol=1e-4)
        assert [r.getMessage() for r in caplog.records if r.name == native.__name__] == [
            "KDP native kernel disabled (KDP_NATIVE=0): using the nn.Module path (slower)"]
        assert policy.model.inference.choose(obs) is policy.model.inference.module

        native.library.cache_clear()
        caplog.clear()
        monkeypatch.setenv("KDP_NATIVE", "1")
        monkeypatch.setenv("KDP_LEROBOT_CACHE", str(tmp_path))  # nothing cached: must build
        monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
        with pytest.raises(RuntimeError, match="failed to build"):
            native.build()
        with caplog.at_level(logging.WARNING, logger=native.__name__):
            for _ in range(3):
                torch.testing.assert_close(policy.model.sample_actions(obs, noise=noise), expected, atol=1e-5,
                                           rtol=1e-4)
        warnings = [r.getMessage() for r in caplog.records if r.name == native.__name__]
        assert len(warnings) == 1 and "native denoiser kernel unavailable" in warnings[0], warnings
        assert [p.name for p in tmp_path.iterdir()] == [".build.lock"]  # no half-written library left behind
    finally:
        monkeypatch.undo()
        native.library.cache_clear()
    assert native.available()


def test_damaged_cached_library_is_rebuilt(monkeypatch, tmp_path):
    import shutil

    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    monkeypatch.setenv("KDP_LEROBOT_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", f"{cc} -Wall")  # CC may carry arguments
    try:
        path = native.build()
        path.write_bytes(b"not a shared library")  # e.g. a crash while writing it
        native.library.cache_clear()
        assert native.available()
        assert path.stat().st_size > 1000
    finally:
        monkeypatch.undo()
        native.library.cache_clear()


def test_concurrent_builds_share_one_library(monkeypatch, tmp_path):
    """Builds into one folder are serialized (file lock): four threads, one library, all loadable."""
    from concurrent.futures import ThreadPoolExecutor

    monkeypatch.setenv("KDP_LEROBOT_CACHE", str(tmp_path))
    with ThreadPoolExecutor(4) as pool:
        paths = list(pool.map(lambda _: native.build(), range(4)))
    assert len(set(paths)) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [".build.lock", paths[0].name]
    native.check_layout(native._load(paths[0]))


# The kernel cache on a shared machine: compiled code is loaded only from folders nobody else can write.


@pytest.fixture
def fresh_library(monkeypatch):
    """library() re-evaluated under the test's monkeypatches, and again (normally) afterwards."""
    native.library.cache_clear()
    yield
    monkeypatch.undo()
    native.library.cache_clear()
    assert native.available()


def private_dir(path):
    path.mkdir(mode=0o700, parents=True)
    path.chmod(0o700)
    return path


def runs_on_module_path(policy) -> bool:
    obs = torch.randn(1, 2, policy.config.observation_dim)
    chosen = policy.model.inference.choose(obs)
    actions = policy.model.sample_actions(obs, noise=torch.randn(1, 8, 2))
    return chosen is policy.model.inference.module and bool(torch.isfinite(actions).all())


def test_cache_writable_by_others_is_refused(monkeypatch, tmp_path, caplog, fresh_library):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    temp = tmp_path / "tmp"  # world-writable but not sticky: another user could swap our folder in it
    temp.mkdir()
    temp.chmod(0o777)
    monkeypatch.setenv("KDP_LEROBOT_CACHE", str(shared))
    monkeypatch.setattr(native.tempfile, "gettempdir", lambda: str(temp))
    policy = make_policy(noise_scheduler_type="DDIM", num_inference_steps=3)
    with caplog.at_level(logging.WARNING, logger=native.__name__):
        assert native.library() is None
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1, warnings
    assert f"kernel cache folder {shared} is writable by other users (mode 0o777)" in warnings[0]
    assert "refusing to load compiled code from it" in warnings[0]
    assert f"inside {temp}, which is writable by other users and not sticky" in warnings[0]
    assert "using the nn.Module path" in warnings[0]
    assert list(shared.iterdir()) == []  # nothing built there either
    assert runs_on_module_path(policy)


def test_per_user_folder_in_sticky_temp_dir_is_used(monkeypatch, tmp_path, caplog, fresh_library):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o775)  # group-writable is refused too
    temp = tmp_path / "tmp"  # like /tmp: world-writable and sticky
    temp.mkdir()
    temp.chmod(0o1777)
    monkeypatch.setenv("KDP_LEROBOT_CACHE", str(shared))
    monkeypatch.setattr(native.tempfile, "gettempdir", lambda: str(temp))
    with caplog.at_level(logging.WARNING, logger=native.__name__):
        lib = native.library()
    assert lib is not None
    (folder,) = temp.iterdir()
    assert folder.name == f"kdp_lerobot-{native._uid()}"
    assert folder.stat().st_mode & 0o7777 == 0o700
    assert lib._name == str(next(folder.glob("kdp_step-*.so")))
    assert f"kernel cache folder {shared} is writable by other users (mode 0o775)" in caplog.text
    assert f"using {folder} instead" in caplog.text


def test_planted_library_is_not_loaded(monkeypatch, tmp_path, caplog, fresh_library):
    folder = private_dir(tmp_path / "cache")
    monkeypatch.setenv("KDP_LEROBOT_CACHE", str(folder))
    path = native.build()
    good = path.read_bytes()

    # Writable by others: anyone could have changed it, so it is built again, not loaded.
    path.write_bytes(b"planted")
    path.chmod(0o666)
    with caplog.at_level(logging.WARNING, logger=native.__name__):
        assert native.build() == path
    assert "is writable by other users (mode 0o666); not loading it" in caplog.text
    assert path.read_bytes() != b"planted" and path.stat().st_mode & 0o022 == 0

    # A symlink (here to a valid library): replaced by a regular file, its target left alone.
    elsewhere = tmp_path / "elsewhere.so"
    elsewhere.write_bytes(good)
    path.unlink()
    path.symlink_to(elsewhere)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=native.__name__):
        lib = native.library()
    assert lib is not None and lib._name == str(path)
    assert "is a symlink; not loading it" in caplog.text
    assert not path.is_symlink() and path.is_file()
    assert elsewhere.read_bytes() == good


def test_cache_folder_of_another_user_is_refused(monkeypatch, tmp_path, caplog, fresh_library):
    folder = private_dir(tmp_path / "cache")
    real_uid = native._uid()
    monkeypatch.setattr(native, "_uid", lambda: real_uid + 4242)  # the folder now belongs to someone else
    monkeypatch.setattr(native, "_cache_dirs", lambda: [folder])
    policy = make_policy(noise_scheduler_type="DDIM", num_inference_steps=3)
    with caplog.at_level(logging.WARNING, logger=native.__name__):
        assert not native.available()
    assert (f"kernel cache folder {folder} is owned by uid {real_uid}, not by this user (uid {real_uid + 4242}); "
            "refusing to load compiled code from it") in caplog.text
    assert list(folder.iterdir()) == []
    assert runs_on_module_path(policy)


def test_fresh_private_cache_folder_is_used(monkeypatch, tmp_path, caplog, fresh_library):
    folder = tmp_path / "new" / "kdp"  # does not exist yet: made 0o700 whatever the umask
    monkeypatch.setattr(native, "_cache_dirs", lambda: [folder])
    previous = os.umask(0o002)
    try:
        with caplog.at_level(logging.WARNING, logger=native.__name__):
            lib = native.library()
    finally:
        os.umask(previous)
    assert lib is not None
    assert [r.getMessage() for r in caplog.records if r.name == native.__name__] == []
    assert folder.stat().st_mode & 0o7777 == folder.parent.stat().st_mode & 0o7777 == 0o700
    (built,) = folder.glob("kdp_step-*.so")
    assert lib._name == str(built)
    assert built.stat().st_mode & 0o022 == 0  # not refused by the next process despite the umask

    link = tmp_path / "link"  # a symlinked folder is checked, and used, as its target
    link.symlink_to(folder, target_is_directory=True)
    monkeypatch.setattr(native, "_cache_dirs", lambda: [link])
    assert native.build() == built

    link.unlink()  # the same link to a folder others can write: refused
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    link.symlink_to(shared, target_is_directory=True)
    with pytest.raises(native.UnsafeCacheError, match=rf"{link} \(-> {shared}\) is writable by other users"):
        native.build()
