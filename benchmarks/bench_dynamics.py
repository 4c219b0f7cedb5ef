"""Speed of the dynamics ensemble (training epochs, imagined steps) against baselines, with goals.

    .venv/bin/python benchmarks/bench_dynamics.py [--quick] [--json FILE] [--seed N]

Data: random-torque episodes of the PR2 reach task in MuJoCo (robot_app.robot.sim.ArmSim), so the
losses are those of the real learning problem. For each hidden size, (500, 500, 500) (the seed
paper's) and (200, 200, 200) (our default), it trains four variants side by side, one epoch of
each in turn (A, B, C, ..., A, B, C, ...) so that a burst of load from elsewhere hits all alike:
a per-member loop of 5 nn.Sequential with their own Adam (the baseline), the batched ensemble in
float32, in bf16 autocast, and in bf16 with torch.compile. Every figure is a median over repeats;
read the ratios (measured in the same run) rather than the absolute numbers. Goals are printed
with PASS/MISS; the exit status is 0 either way. See benchmarks/README.md.

The first line printed is the CPU (robot_app.cpu.header()). Every bf16 figure (the matmul peak,
the bf16 and bf16 + compile trainers, bf16 imagination) needs native bf16 (AVX512_BF16 or AMX):
on a CPU without it bf16 is emulated, hundreds of times slower than float32 (a quick run once
stalled for minutes in the bf16 matmul), so those rows are skipped with a printed note and the
float32 rows and their baselines still run. --quick: 1,110 transitions instead of 22,200, 3
epochs instead of 8, 10 imagined steps instead of 200, 3 repeats, and no torch.compile (tens of
seconds to compile); under 30 s on an AVX2-only 2-core CPU.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from rich import box
from rich.console import Console
from rich.table import Table
from torch import nn

from robot_app import cpu
from robot_app.learning.buffer import TransitionBuffer
from robot_app.learning.dynamics import DynamicsConfig, EnsembleTrainer
from robot_app.robot.sim import ArmSim
from robot_app.tasks import load_task
from _timing import summary, time_interleaved, write_json  # noqa: E402

THREADS = 2
SIZES = ((500, 500, 500), (200, 200, 200))
K, BATCH, TRAJECTORIES = 5, 256, 400
EPOCH_GOAL_S = 1.0  # 5 x (500, 500, 500), ~20k training transitions
LOSS_TOLERANCE = 0.05  # "no worse than float32": within 5 % (different rounding, same seed)
IMAGINE_GOAL = 230_000.0  # imagined steps/s, 400 trajectories grouped by member


@dataclass(frozen=True)
class Counts:
    transitions: int  # collected from the simulator; ~10 % go to the validation split
    epochs: int  # per variant; s/epoch is the median of epochs 2.. (the first warms up)
    matmul_repeats: int
    imagine_steps: int  # steps of each of the 400 imagined trajectories
    imagine_repeats: int
    compile: bool  # also time the bf16 + torch.compile variant (tens of seconds to compile)


DEFAULT_COUNTS = Counts(transitions=22_200, epochs=8, matmul_repeats=7, imagine_steps=200,
                        imagine_repeats=5, compile=True)
QUICK_COUNTS = Counts(transitions=1_110, epochs=3, matmul_repeats=3, imagine_steps=10,
                      imagine_repeats=3, compile=False)


def skipped_variants(counts: Counts, native_bf16: bool) -> list[str]:
    """Notes on the variants this run leaves out, and why (printed, and kept in the JSON)."""
    notes = []
    if not native_bf16:
        notes.append("bf16 skipped (matmul peak, batched bf16, bf16 imagination): "
                     f"{cpu.bf16_refusal()}")
    if not counts.compile:
        notes.append("bf16 + torch.compile skipped: --quick never compiles (tens of seconds)")
    elif not native_bf16:
        notes.append("bf16 + torch.compile skipped: it would compile a bf16 graph on a CPU "
                     "without native bf16")
    return notes


# --- machine -----------------------------------------------------------------------------------

def busy_cores(seconds: float = 1.0) -> float | None:
    """Cores kept busy by other processes: /proc/stat sampled while this one sleeps (Linux)."""
    def read() -> tuple[int, int]:
        with open("/proc/stat", encoding="ascii") as stat:
            ticks = [int(v) for v in stat.readline().split()[1:]]
        return sum(ticks), ticks[3] + ticks[4]  # all, idle + iowait

    try:
        total0, idle0 = read()
        time.sleep(seconds)
        total1, idle1 = read()
    except (OSError, ValueError, IndexError):
        return None
    return (1.0 - (idle1 - idle0) / max(total1 - total0, 1)) * (os.cpu_count() or 1)


# --- machine peak --------------------------------------------------------------------------------

def bench_matmul(counts: Counts, bf16: bool, n: int = 2048) -> dict:
    """GFLOP/s of one (n, n) @ (n, n) torch.mm, float32 and (with `bf16`: only where native)
    under bf16 autocast; bf16_gflops is None when not measured."""
    a, b = torch.randn(n, n), torch.randn(n, n)

    def bf16_mm():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return torch.mm(a, b)

    functions = [lambda: torch.mm(a, b)] + ([bf16_mm] if bf16 else [])
    samples = time_interleaved(functions, counts.matmul_repeats)
    flop = 2.0 * n ** 3
    return {"n": n, "float32_gflops": summary([flop / s / 1e9 for s in samples[0]]),
            "bf16_gflops": summary([flop / s / 1e9 for s in samples[1]]) if bf16 else None}


# --- data ----------------------------------------------------------------------------------------

def pr2_buffer(transitions: int, seed: int) -> tuple[TransitionBuffer, float]:
    """Random-torque episodes of the reach task (30 steps at 10 Hz from the noisy start);
    actions normalised to [-1, 1]^7 (torque = a * task limits). Returns (buffer, wall s)."""
    task = load_task("reach")
    sim, rng = ArmSim(task), np.random.default_rng(seed)
    horizon, noise = task.control.horizon_steps, task.initial.noise_rad
    buffer = TransitionBuffer(transitions, seed=seed)
    start = time.perf_counter()
    while buffer.total_added < transitions:
        sim.reset(task.initial_q + rng.uniform(-noise, noise, 7))
        steps = min(horizon, transitions - buffer.total_added)
        obs, act, nxt = np.empty((steps, 23)), rng.uniform(-1, 1, (steps, 7)), np.empty((steps, 23))
        for t in range(steps):
            obs[t] = sim.observation()
            sim.step(act[t] * task.torque_limits)
            nxt[t] = sim.observation()
        buffer.add(obs, act, nxt)
    return buffer, time.perf_counter() - start


# --- training ------------------------------------------------------------------------------------

class LoopBaseline:
    """Baseline: 5 independent nn.Sequential MLPs with an Adam each, trained one after another
    at every step on the same normalised data as the ensemble; each member its own shuffle."""

    def __init__(self, hidden: tuple[int, ...], x, y, x_val, y_val, seed: int) -> None:
        torch.manual_seed(seed)
        self.x, self.y, self.x_val, self.y_val = x, y, x_val, y_val
        sizes = (x.shape[1], *hidden, y.shape[1])
        self.members = []
        for _ in range(K):
            layers: list[nn.Module] = []
            for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
                layers += [nn.Linear(a, b)] + ([nn.ReLU()] if i < len(sizes) - 2 else [])
            net = nn.Sequential(*layers)
            self.members.append((net, torch.optim.Adam(net.parameters(), lr=1e-3)))

    def fit_one_epoch(self) -> np.ndarray:
        n = self.x.shape[0]
        orders = [torch.randperm(n) for _ in self.members]
        for start in range(0, n, BATCH):
            for (net, optimizer), order in zip(self.members, orders):
                rows = order[start:start + BATCH]
                optimizer.zero_grad(set_to_none=True)
                nn.functional.mse_loss(net(self.x[rows]), self.y[rows]).backward()
                optimizer.step()
        with torch.no_grad():
            return np.array([float(nn.functional.mse_loss(net(self.x_val), self.y_val))
                             for net, _ in self.members])


def _epoch_flop(hidden: tuple[int, ...], n_train: int) -> float:
    """Matmul FLOP of one epoch (forward + backward = 3x forward), all K members."""
    sizes = (30, *hidden, 23)
    per_row = 2.0 * sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))
    return 3.0 * per_row * K * (-(-n_train // BATCH) * BATCH)


def bench_training(buffer: TransitionBuffer, hidden: tuple[int, ...], counts: Counts,
                   seed: int, bf16: bool) -> tuple[dict, dict[str, EnsembleTrainer]]:
    """The loop baseline and the batched trainers, one epoch of each in turn; the bf16 ones
    only with `bf16` (native bf16: DynamicsConfig refuses it elsewhere)."""
    variants: dict[str, object] = {}
    trainers: dict[str, EnsembleTrainer] = {}
    flags: dict[str, dict] = {"batched float32": dict()}
    if bf16:
        flags["batched bf16"] = dict(bf16=True)
    if bf16 and counts.compile:
        flags["batched bf16 + compile"] = dict(bf16=True, compile=True)
    for name, extra in flags.items():
        trainer = EnsembleTrainer(DynamicsConfig(hidden_sizes=hidden, batch_size=BATCH, seed=seed,
                                                 max_epochs_per_data=10_000, **extra))
        trainer.set_data(buffer)
        trainers[name] = variants[name] = trainer
    # The baseline learns from exactly the ensemble's normalised tensors.
    x, y = trainers["batched float32"]._train
    x_val, y_val = trainers["batched float32"]._val
    variants = {"5 x nn.Sequential loop": LoopBaseline(hidden, x, y, x_val, y_val, seed),
                **variants}
    curves: dict[str, list[float]] = {name: [] for name in variants}

    def epoch(name, model):
        def run():
            if isinstance(model, EnsembleTrainer):
                model.stopped[:] = False  # time full epochs: early stopping would skip work
            curves[name].append(float(np.mean(model.fit_one_epoch())))
        return run

    samples = time_interleaved([epoch(n, m) for n, m in variants.items()], counts.epochs,
                                warm=False)
    baseline = statistics.median(samples[0][1:])
    f32_loss = curves["batched float32"][-1]
    out = {"n_train": int(x.shape[0]), "n_validation": int(x_val.shape[0]),
           "epoch_flop": _epoch_flop(hidden, x.shape[0]), "variants": {}}
    for (name, _), walls in zip(variants.items(), samples):
        timed = summary(walls[1:])
        out["variants"][name] = {
            "s_per_epoch": timed, "first_epoch_s": walls[0],
            "over_baseline": timed["median"] / baseline,
            "loss_curve": curves[name], "final_loss": curves[name][-1],
            "loss_over_float32": curves[name][-1] / f32_loss,
        }
    return out, trainers


# --- imagination ---------------------------------------------------------------------------------

def bench_imagination(trainer: EnsembleTrainer, buffer: TransitionBuffer, counts: Counts,
                      seed: int, bf16: bool) -> dict:
    """400 trajectories x imagine_steps of predict(), trajectory i on member i % K, random
    actions, no policy; against predict_all() then row select (same rollouts, same run). In
    float32, and in bf16 too with `bf16` (only where native)."""
    generator = torch.Generator().manual_seed(seed)
    starts = torch.as_tensor(buffer.all_arrays()[0], dtype=torch.float32)
    start_obs = starts[torch.randint(len(starts), (TRAJECTORIES,), generator=generator)]
    actions = torch.rand(counts.imagine_steps, TRAJECTORIES, 7, generator=generator) * 2 - 1
    members, rows = torch.arange(TRAJECTORIES) % K, torch.arange(TRAJECTORIES)
    out = {}
    for precision in ("float32", "bf16") if bf16 else ("float32",):
        model = trainer.model.frozen_copy()
        model.bf16 = precision == "bf16"
        finals = {}

        def grouped():
            obs = start_obs
            for a in actions:
                obs = model.predict(obs, a, members)
            finals["grouped"] = obs

        def all_then_select():
            obs = start_obs
            for a in actions:
                obs = model.predict_all(obs, a)[members, rows]
            finals["all"] = obs

        with torch.no_grad():
            grouped_s, all_s = time_interleaved([grouped, all_then_select],
                                                 counts.imagine_repeats)
        steps = TRAJECTORIES * counts.imagine_steps
        g, a = summary([steps / s for s in grouped_s]), summary([steps / s for s in all_s])
        out[precision] = {"grouped_steps_per_s": g, "all_then_select_steps_per_s": a,
                          "grouped_over_baseline": g["median"] / a["median"],
                          "finite": bool(torch.isfinite(finals["grouped"]).all()),
                          "first_step_max_abs_diff": float(
                              (model.predict(start_obs, actions[0], members)
                               - model.predict_all(start_obs, actions[0])[members, rows])
                              .abs().max())}
    return out


def bench_points_from_joints(trainer: EnsembleTrainer, buffer: TransitionBuffer, counts: Counts,
                             seed: int) -> dict:
    """The imagined steps of predict() grouped, float32, with the points learned (the default)
    against the same sizes with the points from the FK of the predicted joints
    (DynamicsConfig.points_from_joints: the batched torch FK on every step), interleaved. Only
    the cost: the FK model's weights are untrained (its normalisers are fitted), which changes
    no arithmetic."""
    from robot_app.kinematics import ArmKinematics
    from robot_app.learning.dynamics import DynamicsEnsemble

    learned = trainer.model.frozen_copy()
    fk = DynamicsEnsemble(K, learned.hidden_sizes, points_from_joints=True)
    obs_all, act_all, next_all = (torch.as_tensor(a) for a in buffer.all_arrays())
    fk.input_normalizer.fit(torch.cat([obs_all, act_all], 1))
    fk.delta_normalizer.fit((next_all - obs_all)[:, :fk.out_dim])
    fk.set_kinematics(*ArmKinematics.from_task(load_task("reach")).serial_chain())
    fk = fk.frozen_copy()
    generator = torch.Generator().manual_seed(seed)
    start_obs = obs_all[torch.randint(len(obs_all), (TRAJECTORIES,), generator=generator)].float()
    actions = torch.rand(counts.imagine_steps, TRAJECTORIES, 7, generator=generator) * 2 - 1
    members = torch.arange(TRAJECTORIES) % K

    def rollout(model):
        def run():
            obs = start_obs
            for a in actions:
                obs = model.predict(obs, a, members)
        return run

    with torch.no_grad():
        learned_s, fk_s = time_interleaved([rollout(learned), rollout(fk)], counts.imagine_repeats)
    steps = TRAJECTORIES * counts.imagine_steps
    lrn, fkp = summary([steps / s for s in learned_s]), summary([steps / s for s in fk_s])
    return {"learned_points_steps_per_s": lrn, "fk_points_steps_per_s": fkp,
            "fk_over_learned": fkp["median"] / lrn["median"]}


# --- learning per wall-second ---------------------------------------------------------------------

def bench_equal_time(results: dict, small: EnsembleTrainer, counts: Counts) -> dict:
    """Train the (200, 200, 200) float32 trainer on for as many epochs as fit in the wall time
    the (500, 500, 500) float32 one took for its `epochs` (the s/epoch ratio of this run, both
    medians of interleaved epochs), and compare the losses: which learns more per second."""
    big_v, small_v = (results["sizes"][str(s)]["training"]["variants"]["batched float32"]
                      for s in SIZES)
    ratio = big_v["s_per_epoch"]["median"] / small_v["s_per_epoch"]["median"]
    # The FLOP ratio is 5.8: a far larger time ratio means a burst of outside load; cap it.
    target = max(counts.epochs, round(counts.epochs * min(ratio, 8.0)))
    curve = list(small_v["loss_curve"])
    while len(curve) < target:
        small.stopped[:] = False  # keep training: this compares budgets, not stopping rules
        curve.append(float(np.mean(small.fit_one_epoch())))
    return {"s_per_epoch_ratio_500_over_200": ratio, "epochs_500": counts.epochs,
            "loss_500": big_v["final_loss"], "epochs_200": target, "loss_200": curve[-1],
            "loss_200_curve": curve, "loss_200_over_500": curve[-1] / big_v["final_loss"]}


# --- report --------------------------------------------------------------------------------------

def _verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def _spread(summary: dict) -> str:
    return f"±{50 * (summary['max'] - summary['min']) / summary['median']:.0f}%"


def _goals(results: dict) -> dict[str, bool]:
    big, small = (results["sizes"][str(s)] for s in SIZES)
    fast = [v for name, v in big["training"]["variants"].items() if name.startswith("batched")
            and v["loss_over_float32"] <= 1 + LOSS_TOLERANCE]
    # A quick run trains on fewer transitions: scale its epochs to 20k (cost ~ steps per epoch).
    scale = 20_000 / big["training"]["n_train"] if results["meta"]["quick"] else 1.0
    best = min((v["s_per_epoch"]["median"] * scale for v in fast), default=float("inf"))
    scaled = "" if scale == 1 else f" (scaled from {big['training']['n_train']:,})"
    epochs = results["meta"]["counts"]["epochs"]
    imagined = {s: max(v["grouped_steps_per_s"]["median"] for v in r["imagination"].values())
                for s, r in results["sizes"].items()}
    default_f32 = small["imagination"]["float32"]["grouped_steps_per_s"]["median"]
    return {
        f"5x(500,500,500) epoch on 20k <= {EPOCH_GOAL_S:g} s{scaled}, {epochs}-epoch loss <= "
        f"float32 (+{LOSS_TOLERANCE:.0%})": best <= EPOCH_GOAL_S,
        f"imagined >= {IMAGINE_GOAL / 1e3:.0f}k steps/s, (200,200,200) float32 (default)":
            default_f32 >= IMAGINE_GOAL,
        f"imagined >= {IMAGINE_GOAL / 1e3:.0f}k steps/s, (500,500,500) best precision":
            imagined[str(SIZES[0])] >= IMAGINE_GOAL,
    }


def print_report(console: Console, results: dict) -> None:
    mm = results["matmul"]
    bf16 = (f"bf16 {mm['bf16_gflops']['median']:.0f} GFLOP/s {_spread(mm['bf16_gflops'])}"
            if mm["bf16_gflops"] else "bf16 not measured (no native bf16)")
    console.print(f"matmul {mm['n']}x{mm['n']}, {THREADS} threads: float32 "
                  f"{mm['float32_gflops']['median']:.0f} GFLOP/s {_spread(mm['float32_gflops'])},"
                  f" {bf16}; PR2 data: {results['data']['transitions']} "
                  f"transitions in {results['data']['wall_s']:.1f} s")
    peak = mm["float32_gflops"]["median"] * 1e9
    train = Table(title="Training: s per epoch (median of epochs 2..), loss = mean validation MSE "
                  "(normalised delta) after the last epoch", box=box.SIMPLE_HEAD,
                  title_justify="left")
    for column in ("hidden", "variant", "s/epoch", "vs loop", "1st epoch s", "loss",
                   "loss/f32", "f32-peak bound s"):
        train.add_column(column, justify="left" if column in ("hidden", "variant") else "right")
    for size, r in results["sizes"].items():
        t = r["training"]
        for name, v in t["variants"].items():
            train.add_row(size if name.startswith("5 x") else "", name,
                          f"{v['s_per_epoch']['median']:.3f} {_spread(v['s_per_epoch'])}",
                          f"{v['over_baseline']:.2f}", f"{v['first_epoch_s']:.1f}",
                          f"{v['final_loss']:.4f}", f"{v['loss_over_float32']:.3f}",
                          f"{t['epoch_flop'] / peak:.2f}" if name.startswith("5 x") else "")
    console.print(train)
    imag = Table(title=f"Imagination: {TRAJECTORIES} trajectories x "
                 f"{results['meta']['counts']['imagine_steps']} steps, trajectory i on member i % "
                 f"{K}, random actions (steps/s)", box=box.SIMPLE_HEAD, title_justify="left")
    for column in ("hidden", "precision", "predict() grouped", "predict_all + select",
                   "grouped/all", f"goal >= {IMAGINE_GOAL / 1e3:.0f}k"):
        imag.add_column(column, justify="left" if column in ("hidden", "precision") else "right")
    for size, r in results["sizes"].items():
        for precision, v in r["imagination"].items():
            g, a = v["grouped_steps_per_s"], v["all_then_select_steps_per_s"]
            imag.add_row(size, precision, f"{g['median'] / 1e3:.0f}k {_spread(g)}",
                         f"{a['median'] / 1e3:.0f}k {_spread(a)}",
                         f"{v['grouped_over_baseline']:.2f}",
                         _verdict(g["median"] >= IMAGINE_GOAL))
            if v["first_step_max_abs_diff"] > (1e-4 if precision == "float32" else 1e-1):
                console.print(f"WARNING {size} {precision}: predict and predict_all disagree by "
                              f"{v['first_step_max_abs_diff']:.2e}")
    console.print(imag)
    pj = results["points_from_joints"]
    console.print(f"Points from the joints ({SIZES[1]}, float32, predict() grouped): "
                  f"{pj['fk_points_steps_per_s']['median'] / 1e3:.0f}k steps/s "
                  f"{_spread(pj['fk_points_steps_per_s'])} against "
                  f"{pj['learned_points_steps_per_s']['median'] / 1e3:.0f}k with the points "
                  f"learned ({pj['fk_over_learned']:.2f}x)")
    eq = results["equal_time"]
    console.print(f"Equal wall time, float32: (500,500,500) after {eq['epochs_500']} epochs: loss "
                  f"{eq['loss_500']:.4f}; (200,200,200) after {eq['epochs_200']} epochs (the same "
                  f"time at {eq['s_per_epoch_ratio_500_over_200']:.2f}x cheaper epochs): loss "
                  f"{eq['loss_200']:.4f} ({eq['loss_200_over_500']:.2f}x)")
    meta = results["meta"]
    for note in meta["skipped"]:
        console.print(f"NOTE {note}")
    for goal, ok in meta["goals"].items():
        console.print(f"{_verdict(ok)}  {goal}")
    busy = meta["busy_cores_other_processes"]
    shown = " / ".join("?" if b is None else f"{b:.1f}" for b in (busy["before"], busy["after"]))
    console.print(f"goals met: {sum(meta['goals'].values())}/{len(meta['goals'])}   "
                  f"({'quick' if meta['quick'] else 'default'} run, {meta['wall_s']:.1f} s; "
                  f"± is half the min-max range; cores busy with other processes before / after: "
                  f"{shown} of {os.cpu_count()})")
    if max((b or 0.0) for b in busy.values()) > 0.3:
        console.print("NOTE: other processes were using the CPU; they slow 2-thread torch "
                      "several-fold here, so read the ratios, or run again on a quiet machine")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small counts (smoke test, < 30 s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write every number here")
    parser.add_argument("--seed", type=int, default=0, help="seed of data, weights and actions")
    args = parser.parse_args(argv)
    counts = QUICK_COUNTS if args.quick else DEFAULT_COUNTS
    torch.set_num_threads(THREADS)
    console = Console(width=130)
    console.print(cpu.header(), highlight=False)
    native = cpu.native_bf16()
    skipped = skipped_variants(counts, native)
    for note in skipped:  # now, not only in the report: a reader waits minutes otherwise
        console.print(f"NOTE {note}", highlight=False)
    started, busy_before = time.perf_counter(), busy_cores()

    results: dict = {"matmul": bench_matmul(counts, native), "sizes": {}}
    buffer, data_s = pr2_buffer(counts.transitions, args.seed)
    results["data"] = {"task": "reach", "transitions": len(buffer), "wall_s": data_s}
    float32_trainers = {}
    for hidden in SIZES:
        training, trainers = bench_training(buffer, hidden, counts, args.seed, native)
        float32_trainers[hidden] = trainers["batched float32"]
        results["sizes"][str(hidden)] = {
            "training": training,
            "imagination": bench_imagination(float32_trainers[hidden], buffer, counts, args.seed,
                                             native)}
    results["equal_time"] = bench_equal_time(results, float32_trainers[SIZES[1]], counts)
    results["points_from_joints"] = bench_points_from_joints(float32_trainers[SIZES[1]], buffer,
                                                             counts, args.seed)
    results["meta"] = {
        "quick": args.quick, "seed": args.seed, "counts": asdict(counts), "goals": {},
        "threads": THREADS, "cpu": {**asdict(cpu.detect()), "native_bf16": native,
                                    "header": cpu.header()},
        "skipped": skipped,
        "busy_cores_other_processes": {"before": busy_before, "after": busy_cores()},
        "python": sys.version.split()[0], "torch": torch.__version__,
        "numpy": np.__version__, "platform": platform.platform(), "cpu_count": os.cpu_count()}
    results["meta"]["goals"] = _goals(results)
    results["meta"]["wall_s"] = time.perf_counter() - started
    print_report(console, results)
    write_json(args.json, results)
    return 0  # a benchmark reports; it does not fail on a missed goal


if __name__ == "__main__":
    sys.exit(main())
