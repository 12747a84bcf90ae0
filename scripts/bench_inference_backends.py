"""Inference backends of the KDP denoiser, measured in one run on a trained checkpoint.

    .venv/bin/python scripts/bench_inference_backends.py --policy checkpoints/kdp_small --threads 1

Candidates (each runs a whole decision: observation encoded once, then the reverse process):

* ``module``: the ``nn.Module`` denoiser itself in eval mode (``encode_obs`` once per decision,
  ``denoise`` per step), what :class:`~kdp_lerobot.policy.backends.ModuleBackend` runs;
* ``torch.compile``: one denoising step compiled by Inductor (CPU code generation, static shapes,
  ``fullgraph``). The module's MoE dispatch groups tokens per expert with data-dependent sizes, which
  a static graph cannot hold, so this step computes every expert on every token, gated by the top-k
  weights (the same function, 4x the expert arithmetic at top-2 of 8). Compile time is reported apart;
* ``onnxruntime``: the same static step exported to ONNX and run by ONNX Runtime (if installed);
* ``C kernel``: :class:`~kdp_lerobot.policy.backends.NativeBackend` (``kernels/kdp_step.c``);
* ``pytorch layout``: the removed ``fast_inference.FastDenoiser`` path, only where that module still
  exists (older checkouts).

Per row: median wall ms per call (one call decides the whole batch), median CPU ms of the calling
thread per call (less sensitive to other processes on the machine than wall time), decisions/s,
the largest difference from the module's actions on the same noise, and the load average.
DDIM-10 rows are deterministic given the noise; DDPM-100 rows draw their noise from one generator.
``--quick``: a smoke run (few steps, one repeat, no compilation).

``--router-inputs token,scene,token+scene,task``: instead, the routing designs
(``KDPConfig.router_input``) at the checkpoint's size with random weights (seed 0), on its real
observations: per design the C kernel (where it runs the design) and the module, and the experts a
decision reads per layer (distinct experts chosen by any token at any step, mean over the samples).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

import kdp_lerobot  # noqa: F401
from kdp_lerobot.evaluation.benchmark import PolicyActor
from kdp_lerobot.policy.moe import SparseMoE
from kdp_lerobot.policy.sampling import sample_loop

SCRIPTS = Path(__file__).resolve().parent


def real_observations(actor: PolicyActor, n: int) -> torch.Tensor:
    """n normalized observations [n, n_obs, obs_dim] of expert drives through every scenario."""
    spec = importlib.util.spec_from_file_location("bench_checkpoint_latency", SCRIPTS / "bench_checkpoint_latency.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    import numpy as np

    raw = mod.observations(n, actor)[:n]  # n per scenario: more than enough
    batch = {
        "observation.state": torch.from_numpy(np.stack([o["agent_pos"] for o in raw])),
        "observation.environment_state": torch.from_numpy(np.stack([o["environment_state"] for o in raw])),
    }
    model = actor.policy.model
    with torch.inference_mode():
        pre = actor.pre(batch)
    obs = model.build_obs({k: pre[k] for k in model.obs_keys})  # [n, obs_dim]: the first step of an episode
    return obs.unsqueeze(1).expand(-1, model.config.n_obs_steps, -1).contiguous().clone()


# -------------------------------------------------------------------------------------------------
# Candidates: make(model) -> (decide(obs, noise, generator) -> actions, seconds spent compiling)
# -------------------------------------------------------------------------------------------------
def module_candidate(model):
    try:
        from kdp_lerobot.policy.backends import ModuleBackend
    except ImportError:
        ModuleBackend = None  # noqa: N806  (older checkout: the same loop, written out)
    coef = model.coefficients()
    if ModuleBackend is not None:
        backend = ModuleBackend(model.denoiser)

        def decide(obs, noise, generator):
            with torch.inference_mode():
                return backend.prepare(obs, coef).sample(coef, noise, generator)

        return decide, 0.0
    net = model.denoiser  # older checkout: the module's forward at every step

    def decide(obs, noise, generator):
        with torch.inference_mode():
            b = obs.shape[0]
            return sample_loop(lambda x, i: net(x, torch.full((b,), coef.timesteps[i]), obs)[0], coef, noise,
                               generator)

    return decide, 0.0


def moe_all_experts_gated(moe: SparseMoE, x: torch.Tensor) -> torch.Tensor:
    """The MoE with static shapes: every expert on every token, weighted by the top-k gate (0 elsewhere)."""
    x2d = x.reshape(-1, moe.dim)
    r = moe.route(x2d)
    gate = torch.zeros(x2d.shape[0], moe.n_experts, dtype=x.dtype).scatter(1, r.topk_idx, r.topk_weight.to(x.dtype))
    h = moe.act(torch.einsum("td,ndh->nth", x2d, moe.w1) + moe.b1[:, None])
    y = torch.einsum("nth,nhd->ntd", h, moe.w2) + moe.b2[:, None]
    return torch.einsum("tn,ntd->td", gate, y).view_as(x)


class StaticStep(torch.nn.Module):
    """One denoiser call with static shapes: (sample [B,H,A], time token [B,d], obs tokens [B,n_obs,d]) -> pred."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, sample, time_tok, obs_tok):
        net = self.net
        memory = torch.cat([time_tok.unsqueeze(1), obs_tok], dim=1)
        x = net.input_emb(sample) + net.pos_emb
        for layer in net.layers:
            x = x + layer.self_attn(layer.ln1(x))
            x = x + layer.cross_attn(layer.ln2(x), memory)
            y = layer.ln3(x)
            x = x + (moe_all_experts_gated(layer.ffn, y) if isinstance(layer.ffn, SparseMoE) else layer.ffn(y)[0])
        return net.head(net.ln_f(x))


def _static_inputs(model, obs):
    net = model.denoiser
    coef = model.coefficients()
    with torch.no_grad():
        return net.encode_obs(obs), net.encode_time(torch.tensor(coef.timesteps))


def compile_candidate(model, obs, noise):
    import torch._inductor.config as inductor_config

    inductor_config.force_disable_caches = True  # a cold compile (no on-disk cache of an earlier run)
    step = torch.compile(StaticStep(model.denoiser).eval(), dynamic=False, fullgraph=True)
    coef = model.coefficients()
    t0 = time.perf_counter()
    with torch.no_grad():
        obs_tok, time_tok = _static_inputs(model, obs)
        step(noise, time_tok[0].expand(obs.shape[0], -1), obs_tok)  # compiles
    compile_s = time.perf_counter() - t0

    def decide(obs, noise, generator):
        with torch.no_grad():
            obs_tok, time_tok = _static_inputs(model, obs)
            b = obs.shape[0]
            return sample_loop(lambda x, i: step(x, time_tok[i].expand(b, -1), obs_tok), coef, noise, generator)

    return decide, compile_s


def onnx_candidate(model, obs, noise, threads, workdir: Path):
    import onnxruntime as ort

    step = StaticStep(model.denoiser).eval()
    coef = model.coefficients()
    b = obs.shape[0]
    path = workdir / f"kdp_step_b{b}.onnx"
    t0 = time.perf_counter()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs_tok, time_tok = _static_inputs(model, obs)
        torch.onnx.export(step, (noise, time_tok[0].expand(b, -1).contiguous(), obs_tok), str(path),
                          input_names=["sample", "time_tok", "obs_tok"], output_names=["pred"], dynamo=False)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    export_s = time.perf_counter() - t0

    def decide(obs, noise, generator):
        with torch.no_grad():
            obs_tok, time_tok = _static_inputs(model, obs)
            o = obs_tok.numpy()
            ts = [time_tok[i].expand(obs.shape[0], -1).contiguous().numpy() for i in range(coef.num_steps)]

            def denoise(x, i):
                out = sess.run(None, {"sample": x.contiguous().numpy(), "time_tok": ts[i], "obs_tok": o})[0]
                return torch.from_numpy(out)

            return sample_loop(denoise, coef, noise, generator)

    return decide, export_s


def native_candidate(model):
    coef = model.coefficients()
    try:
        from kdp_lerobot.policy.backends import NativeBackend
    except ImportError:  # older checkout: FastDenoiser's C path
        def decide(obs, noise, generator):
            model.fast.use_native = True
            return model.sample_actions(obs, noise=noise, generator=generator)

        return decide, 0.0
    backend = NativeBackend(model.denoiser)
    if not backend.available():
        raise RuntimeError("C kernel unavailable (no compiler, or KDP_NATIVE=0)")

    def decide(obs, noise, generator):
        with torch.inference_mode():
            return backend.prepare(obs, coef).sample(coef, noise, generator)

    return decide, 0.0


def layout_candidate(model):
    if not hasattr(model, "fast"):
        raise RuntimeError("removed (fast_inference.py no longer exists)")

    def decide(obs, noise, generator):
        model.fast.use_native = False
        try:
            return model.sample_actions(obs, noise=noise, generator=generator)
        finally:
            model.fast.use_native = True

    return decide, 0.0


# -------------------------------------------------------------------------------------------------
def timed(decide, obs, noise, repeats: int) -> tuple[list[float], list[float]]:
    """Wall and CPU seconds (this thread's: every candidate computes in the calling thread at 1 thread)."""
    wall, cpu = [], []
    for r in range(repeats + 1):
        g = torch.Generator().manual_seed(r)
        t0, c0 = time.perf_counter(), time.thread_time()
        decide(obs, noise, g)
        if r:  # the first call warms caches (weights, time tokens)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    return wall, cpu


def routing_designs(args, designs: list[str]) -> None:
    """Latency of each routing design (random weights at the checkpoint's size), kernel and module."""
    import dataclasses

    from kdp_lerobot.policy.backends import ModuleBackend, NativeBackend
    from kdp_lerobot.policy.modeling_kdp import KDPPolicy

    schedules = [("DDPM", 4), ("DDIM", 2)] if args.quick else [("DDPM", 100), ("DDIM", 10)]
    batches = [int(b) for b in args.batches.split(",")]
    actor = PolicyActor(args.policy, "cpu", {})
    all_obs = real_observations(actor, max(batches))
    rows = ["| router_input | backend | schedule | B | ms / call (median) | CPU ms / call | decisions/s | "
            "experts read / layer / decision | max abs diff vs module | load avg (1 min) |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for sched, steps in schedules:
        repeats = 1 if args.quick else (args.repeats if sched == "DDPM" else 5 * args.repeats)
        for design in designs:
            cfg = dataclasses.replace(actor.policy.config, router_input=design, task_names=None,
                                      noise_scheduler_type=sched, num_inference_steps=steps)
            torch.manual_seed(0)
            model = KDPPolicy(cfg).eval().model
            coef = model.coefficients()
            backends = {"module": ModuleBackend(model.denoiser), "C kernel": NativeBackend(model.denoiser)}
            for b in batches:
                obs = all_obs[:b].clone()
                category = torch.arange(b) % max(cfg.n_categories, 1) if design == "task" else None
                noise = torch.randn(b, cfg.horizon, model.action_dim, generator=torch.Generator().manual_seed(0))
                reference = None
                for label, backend in backends.items():
                    if not backend.supports(obs):
                        rows.append(f"| {design} | {label} | {sched}-{steps} | {b} | not supported (module path) "
                                    "| - | - | - | - | - |")
                        print(rows[-1], flush=True)
                        continue

                    def decide(obs, noise, generator, backend=backend, capture=False):
                        with torch.inference_mode():
                            dec = backend.prepare(obs, coef, capture=capture, category=category)
                            return dec.sample(coef, noise, generator), dec.routing_sums

                    out, sums = decide(obs, noise, torch.Generator().manual_seed(0), capture=True)
                    reference = out if reference is None else reference
                    read = (sums[1].view(cfg.n_layer, b, -1, cfg.n_experts).sum(2) > 0).sum(-1).float().mean()
                    load0 = os.getloadavg()[0]
                    times, cpu = timed(decide, obs, noise, repeats)
                    load = max(load0, os.getloadavg()[0])
                    med = statistics.median(times)
                    rows.append(f"| {design} | {label} | {sched}-{steps} | {b} | {med * 1e3:.1f} | "
                                f"{statistics.median(cpu) * 1e3:.1f} | {b / med:.0f} | {float(read):.1f} | "
                                f"{float((out - reference).abs().max()):.1e} | {load:.2f} |")
                    print(rows[-1], flush=True)
    table = "\n".join(rows)
    footer = (f"{args.threads} torch thread(s), {os.cpu_count()} CPUs, torch {torch.__version__}, random weights "
              f"(seed 0) at the size of {args.policy}, {args.repeats} DDPM / {5 * args.repeats} DDIM decisions per row"
              + (" (quick)" if args.quick else ""))
    print("\n" + table + "\n\n" + footer)
    if args.out:
        Path(args.out).write_text(table + "\n\n" + footer + "\n")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", default="checkpoints/kdp_small")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=10, help="decisions timed per row (DDIM-10 rows: 5x as many)")
    p.add_argument("--batches", default="1,16")
    p.add_argument("--only", default="module,compile,onnxruntime,native",
                   help="candidates (add \"layout\" on an older checkout that still has fast_inference.py)")
    p.add_argument("--quick", action="store_true", help="smoke run: DDPM-4 / DDIM-2, 1 repeat, no torch.compile")
    p.add_argument("--out", help="also write the Markdown table to this file")
    p.add_argument("--router-inputs", help="comma list of routing designs (token,scene,token+scene,task): measure "
                                           "those instead of the candidates (random weights, module and C kernel)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.router_inputs:
        routing_designs(args, args.router_inputs.split(","))
        return
    only = set(args.only.split(","))
    if args.quick:
        only.discard("compile")
    schedules = [("DDPM", 4), ("DDIM", 2)] if args.quick else [("DDPM", 100), ("DDIM", 10)]
    batches = [int(b) for b in args.batches.split(",")]
    workdir = Path(os.environ.get("TMPDIR", "/tmp")) / f"kdp_bench_onnx_{os.getpid()}"
    workdir.mkdir(parents=True, exist_ok=True)

    rows = ["| candidate | schedule | B | ms / call (median) | CPU ms / call | decisions/s | compile / export s | "
            "max abs diff vs module | load avg (1 min) |", "|---|---|---|---|---|---|---|---|---|"]
    notes = []
    for sched, steps in schedules:
        actor = PolicyActor(args.policy, "cpu", {"noise_scheduler_type": sched, "num_inference_steps": steps})
        model = actor.policy.model
        all_obs = real_observations(actor, max(batches))
        repeats = 1 if args.quick else (args.repeats if sched == "DDPM" else 5 * args.repeats)
        for b in batches:
            obs = all_obs[:b].clone()
            noise = torch.randn(b, model.config.horizon, model.action_dim, generator=torch.Generator().manual_seed(0))
            reference = None
            for name in ("module", "compile", "onnxruntime", "native", "layout"):
                if name not in only and not (name == "module" and reference is None):
                    continue
                label = {"module": "module (eager, obs encoded once)", "compile": "torch.compile step (Inductor)",
                         "onnxruntime": "ONNX Runtime step", "native": "C kernel",
                         "layout": "PyTorch inference layout (removed)"}[name]
                try:
                    if name == "module":
                        decide, setup_s = module_candidate(model)
                    elif name == "compile":
                        decide, setup_s = compile_candidate(model, obs, noise)
                    elif name == "onnxruntime":
                        decide, setup_s = onnx_candidate(model, obs, noise, args.threads, workdir)
                    elif name == "native":
                        decide, setup_s = native_candidate(model)
                    else:
                        decide, setup_s = layout_candidate(model)
                    out = decide(obs, noise, torch.Generator().manual_seed(0))
                    if name == "module":
                        reference = out
                    diff = float((out - reference).abs().max())
                    load0 = os.getloadavg()[0]
                    times, cpu = timed(decide, obs, noise, repeats)
                    load = max(load0, os.getloadavg()[0])
                except Exception as exc:  # a candidate that cannot run here is reported, not fatal
                    notes.append(f"{label}, {sched}-{steps}, B={b}: not run ({type(exc).__name__}: {exc})"[:300])
                    print(notes[-1], file=sys.stderr, flush=True)
                    continue
                med = statistics.median(times)
                if name not in only:
                    continue  # the module ran only as the reference
                setup = f"{setup_s:.1f}" if setup_s else "-"
                rows.append(f"| {label} | {sched}-{steps} | {b} | {med * 1e3:.1f} | {statistics.median(cpu) * 1e3:.1f} | "
                            f"{b / med:.0f} | {setup} | {diff:.1e} | {load:.2f} |")
                print(rows[-1], flush=True)
    table = "\n".join(rows)
    footer = (f"{args.threads} torch thread(s) (ONNX Runtime: the same intra-op threads), {os.cpu_count()} CPUs, "
              f"torch {torch.__version__}, {args.repeats} DDPM / {5 * args.repeats} DDIM decisions per row"
              + (" (quick)" if args.quick else ""))
    print("\n" + table + "\n\n" + footer)
    for n in notes:
        print("-", n)
    if args.out:
        Path(args.out).write_text(table + "\n\n" + footer + "\n" + "".join(f"- {n}\n" for n in notes))


if __name__ == "__main__":
    main()
