"""rlcourse's agents against Stable-Baselines3: same machine, same run, same env, budget and
(where rl-zoo has tuned values) hyperparameters, over several seeds; plus the raw env step rates.

    python -m benchmarks                                   # every task, 10 seeds
    python -m benchmarks --seeds 1 --tasks ppo --budget-scale 0.1   # a quick check of the harness

Every run is a fresh subprocess (``python -m benchmarks.agents --job ...``) with one thread
(``OMP_NUM_THREADS=1``, ``torch.set_num_threads(1)``), so no run inherits another's warm caches,
allocator or thread pool. Runs go one after another, interleaved by seed: rlcourse seed 0, SB3
seed 0, rlcourse seed 1, … — load that changes during the benchmark hits both libraries alike.
The wall time covers building the envs and networks and training (rlcourse: the ``train_*``
call; SB3: its vectorised envs, the model and ``learn``); imports, torch's one-time lazy imports
and the evaluation are excluded.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from benchmarks import report
from rlcourse import stats

EVAL_EPISODES = 20


@dataclass(frozen=True)
class Task:
    """One comparison: an env, a budget, a return threshold, and each library's settings."""

    title: str
    env_id: str
    budget: int
    threshold: float
    rlcourse: str  # "module:function" of the rlcourse agent
    sb3: str  # the Stable-Baselines3 algorithm class
    n_envs: int = 1
    rlcourse_hp: dict[str, Any] = field(default_factory=dict)
    # rl-zoo's notation: "lin_X" is a schedule falling linearly from X to 0 over training.
    sb3_hp: dict[str, Any] = field(default_factory=dict)
    target_ratio: float | None = None  # target for rlcourse / SB3 time to threshold (IQM)
    # Both libraries train networks of the same sizes; if not, the ratio gets no verdict.
    same_networks: bool = True
    note: str = ""
    # rlcourse defaults the note refers to: their values, read from the run's config, go in the
    # report.
    show: tuple[str, ...] = ()


# rl-zoo hyperparams/dqn.yml, CartPole-v1, in each library's names (the network apart).
DQN_ZOO = dict(learning_rate=2.3e-3, anneal_lr=False, batch_size=64, buffer_size=100_000,
               learning_starts=1_000, gamma=0.99, train_freq=256, gradient_steps=128,
               target_update_interval=128, exploration_fraction=0.16, epsilon_end=0.04)
SB3_DQN_ZOO = dict(learning_rate=2.3e-3, batch_size=64, buffer_size=100_000,
                   learning_starts=1_000, gamma=0.99, target_update_interval=10, train_freq=256,
                   gradient_steps=128, exploration_fraction=0.16, exploration_final_eps=0.04)

# How rlcourse's SAC update differs from SB3's (sac.py `_update`, SB3's `SAC.train`).
SAC_ORDER = ("The two SAC implementations also update differently: rlcourse's sums its three "
             "losses (critics, actor, temperature) and takes one backward pass and one Adam "
             "step for all of them, the actor's loss seeing the critics before their update; "
             "SB3 takes three steps in turn, temperature, critics, then the actor against the "
             "critics just updated. The ratio compares these two update orders as well as the "
             "code.")

TASKS: dict[str, Task] = {
    # rl-zoo hyperparams/ppo.yml, CartPole-v1 (tuned).
    "ppo": Task(
        "PPO, CartPole-v1, 8 envs", "CartPole-v1", 100_000, 475.0, "rlcourse.ppo:train_ppo", "PPO",
        n_envs=8,
        rlcourse_hp=dict(n_envs=8, n_steps=32, batch_size=256, n_epochs=20, gamma=0.98, lam=0.8,
                         learning_rate=1e-3, clip_eps=0.2, anneal_lr=True, anneal_clip=True,
                         ent_coef=0.0),
        sb3_hp=dict(n_steps=32, batch_size=256, n_epochs=20, gamma=0.98, gae_lambda=0.8,
                    learning_rate="lin_0.001", clip_range="lin_0.2", ent_coef=0.0),
        target_ratio=0.5,
        note="rl-zoo's tuned CartPole-v1 values for both (8 envs, 32 steps, batch 256, 20 "
             "epochs, γ 0.98, λ 0.8, lr and clip linear from 0.001 and 0.2, no entropy bonus); "
             "64-64 tanh actor and critic in both."),
    # rl-zoo hyperparams/dqn.yml, CartPole-v1 ("almost tuned"), network included.
    "dqn": Task(
        "DQN, CartPole-v1, 256-256 net", "CartPole-v1", 50_000, 475.0,
        "rlcourse.q_learning:train_dqn", "DQN",
        rlcourse_hp=dict(DQN_ZOO, hidden=(256, 256)),
        sb3_hp=dict(SB3_DQN_ZOO, policy_kwargs={"net_arch": [256, 256]}),
        target_ratio=0.5,
        note="rl-zoo's CartPole-v1 values for both, network included (lr 2.3e-3, batch 64, "
             "buffer 100k, learning starts 1000, γ 0.99, 128 gradient steps every 256 env "
             "steps, ε to 0.04 over 16 %, 256-256 ReLU net). SB3 counts "
             "`target_update_interval=10` in env steps, rlcourse in gradient steps: with "
             "training every 256 env steps both copy the target network once per round."),
    # The same, with the network train_dqn uses by default: one hidden layer of 256.
    "dqn_256": Task(
        "DQN, CartPole-v1, 256 net", "CartPole-v1", 50_000, 475.0,
        "rlcourse.q_learning:train_dqn", "DQN",
        rlcourse_hp=dict(DQN_ZOO, hidden=(256,)),
        sb3_hp=dict(SB3_DQN_ZOO, policy_kwargs={"net_arch": [256]}),
        target_ratio=0.5,
        note="As above, with one hidden layer of 256 ReLUs in both: `train_dqn`'s default, "
             "which solves CartPole-v1 as reliably in our runs at half the cost per gradient "
             "step (no 256×256 matrix product, a quarter of Adam's parameters)."),
    # rl-zoo hyperparams/a2c.yml, CartPole-v1: only n_envs and ent_coef are set there.
    "a2c": Task(
        "A2C, CartPole-v1, 8 envs", "CartPole-v1", 200_000, 475.0,
        "rlcourse.actor_critic:train_a2c", "A2C", n_envs=8,
        rlcourse_hp=dict(n_envs=8, ent_coef=0.0),
        sb3_hp=dict(ent_coef=0.0),
        note="rl-zoo sets only 8 envs and no entropy bonus for CartPole-v1 (and 500k steps; "
             "200k here); everything else is each library's default (SB3: 5 steps per update, "
             "RMSprop with lr 7e-4, γ 0.99, λ 1, 64-64 tanh nets).",
        show=("n_steps", "gamma", "lam", "learning_rate", "hidden")),
    # rl-zoo hyperparams/sac.yml, Pendulum-v1: 20k steps, lr 1e-3, the rest SB3's defaults.
    "sac": Task(
        "SAC, Pendulum-v1", "Pendulum-v1", 20_000, -200.0, "rlcourse.sac:train_sac", "SAC",
        rlcourse_hp=dict(learning_rate=1e-3, batch_size=256, buffer_size=1_000_000, gamma=0.99,
                         tau=0.005, learning_starts=100, gradient_steps=1),
        sb3_hp=dict(learning_rate=1e-3),
        target_ratio=0.33, same_networks=False,
        note="rl-zoo tunes only lr 1e-3 for Pendulum-v1; both use SB3's defaults otherwise "
             "(batch 256, buffer 1M, γ 0.99, τ 0.005, 100 random steps, one update per step, "
             "automatic temperature) except the networks: SB3's default 256-256, rlcourse's "
             "default size, so this row compares more computation with less and gets no "
             "verdict; the next row compares like with like.",
        show=("hidden",)),
    # The same with one network for both, rlcourse's 64-64: the ratio then measures the code.
    "sac_64": Task(
        "SAC, Pendulum-v1, 64-64 nets", "Pendulum-v1", 20_000, -200.0, "rlcourse.sac:train_sac",
        "SAC",
        rlcourse_hp=dict(learning_rate=1e-3, batch_size=256, buffer_size=1_000_000, gamma=0.99,
                         tau=0.005, learning_starts=100, gradient_steps=1, hidden=(64, 64)),
        sb3_hp=dict(learning_rate=1e-3, policy_kwargs={"net_arch": [64, 64]}),
        target_ratio=0.33,
        note="As above, with the same 64-64 ReLU actor and critics in both libraries, so that "
             "the ratio compares the implementations and not the network sizes. " + SAC_ORDER,
        show=("hidden",)),
}

ENV_RATES = [  # (env id, vector copies, target steps/s)
    ("CartPole-v1", 1, None),
    ("CartPole-v1", 8, None),
    ("Pendulum-v1", 1, None),
    ("ArmReach-v0", 1, 20_000),
]


# ---- inside the subprocess: one run -------------------------------------------------------------


def _prepare_process() -> None:
    """One torch thread, and torch's one-time lazy imports paid before any timer starts.

    The first optimizer a process builds imports ``torch._dynamo`` (seconds on this kind of
    machine); it is the same for both libraries and not part of either's training.
    """
    import torch

    torch.set_num_threads(1)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])


def run_rlcourse(task: Task, seed: int, budget: int) -> dict[str, Any]:
    module_name, function = task.rlcourse.split(":")
    try:
        train = getattr(importlib.import_module(module_name), function)
    except (ImportError, AttributeError) as error:
        raise Unavailable(f"{module_name}.{function} is not available "
                          f"({type(error).__name__}: {error})") from None
    from rlcourse.core import evaluate

    start, cpu = time.perf_counter(), time.process_time()
    result = train(task.env_id, budget, seed=seed, progress=False, **task.rlcourse_hp)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    shown = {k: repr(getattr(result.config, k)) for k in task.show}
    return {"wall_s": wall, "cpu_s": cpu, "defaults": shown,
            "history": [(int(s), float(r)) for s, r in result.history],
            "final_returns": evaluate(task.env_id, result.act, EVAL_EPISODES).tolist()}


def _sb3_value(value: Any) -> Any:
    """rl-zoo's ``lin_X`` (X at the start, 0 at the end) as SB3's schedule of progress remaining."""
    if isinstance(value, str) and value.startswith("lin_"):
        start = float(value[4:])
        return lambda progress_remaining: progress_remaining * start
    return value


def run_sb3(task: Task, seed: int, budget: int) -> dict[str, Any]:
    try:
        import stable_baselines3
    except ImportError as error:
        raise Unavailable(f"Stable-Baselines3 is not installed (pip install -e '.[bench]'): "
                          f"{error}") from None
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import Logger

    import rlcourse.envs  # noqa: F401 (registers the course's envs)
    from rlcourse.core import evaluate

    history: list[tuple[int, float]] = []

    class Episodes(BaseCallback):
        """Finished episodes as RecordEpisodeStatistics reports them, at the env step they end."""

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    history.append((self.num_timesteps, float(info["episode"]["r"])))
            return True

    # Timed like rlcourse's train_*, which also builds its envs and networks.
    start, cpu = time.perf_counter(), time.process_time()
    env = sb3_envs(task, seed)
    model = getattr(stable_baselines3, task.sb3)(
        "MlpPolicy", env, seed=seed, device="cpu", verbose=0,
        **{k: _sb3_value(v) for k, v in task.sb3_hp.items()})
    model.set_logger(Logger(folder=None, output_formats=[]))  # no log folder left in /tmp
    model.learn(total_timesteps=budget, callback=Episodes())
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    env.close()

    def act(obs):
        return model.predict(obs, deterministic=True)[0]

    return {"wall_s": wall, "cpu_s": cpu, "history": history,
            "final_returns": evaluate(task.env_id, act, EVAL_EPISODES).tolist()}


def sb3_envs(task: Task, seed: int):
    """SB3's ``DummyVecEnv`` of ``task.n_envs`` envs made as rlcourse's collector makes them
    (``rlcourse.rollout.recorded_env``: Gymnasium's ``RecordEpisodeStatistics`` counts the
    episodes of both libraries), seeded as SB3's ``make_vec_env`` seeds its envs."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from rlcourse.rollout import recorded_env

    def make(rank: int):
        def init():
            env = recorded_env(task.env_id)
            env.action_space.seed(seed + rank)
            return env

        return init

    envs = DummyVecEnv([make(rank) for rank in range(task.n_envs)])
    envs.seed(seed)
    return envs


def env_rate(env_id: str, n_envs: int, steps: int, repeats: int = 3) -> dict[str, Any]:
    """Env steps/s with random actions drawn beforehand: best of ``repeats`` timed passes.

    One env is stepped raw (``gym.make`` and its default wrappers); several as the agents step
    them, by rlcourse's rollout collector (same-step autoreset, episode statistics included).
    """
    import gymnasium as gym
    import numpy as np

    import rlcourse.envs  # noqa: F401 (registers the course's envs)
    from rlcourse.rollout import RolloutCollector

    env = gym.make(env_id)
    env.action_space.seed(0)
    calls = max(1, steps // n_envs)
    actions = [env.action_space.sample() for _ in range(calls * n_envs)]
    batches = np.array(actions).reshape(calls, n_envs, *env.action_space.shape)

    def replay(obs: np.ndarray, steps_taken: int) -> np.ndarray:  # the collector's policy
        return batches[steps_taken // n_envs]

    best = 0.0
    for r in range(repeats):
        if n_envs == 1:
            env.reset(seed=r)
            start = time.perf_counter()
            for a in actions:
                _, _, terminated, truncated, _ = env.step(a)
                if terminated or truncated:
                    env.reset()
            elapsed = time.perf_counter() - start
        else:
            collector = RolloutCollector(env_id, n_envs, r, who="env_rate",
                                         actions=(gym.spaces.Space,), total_steps=calls * n_envs,
                                         progress=False)
            start = time.perf_counter()
            collector.collect(replay, calls)
            elapsed = time.perf_counter() - start
            collector.close()
        best = max(best, calls * n_envs / elapsed)
    env.close()
    return {"steps_per_s": best, "steps": calls * n_envs}


class Unavailable(Exception):
    """What a run needs does not exist (yet): the message says what."""


def _function_name(key: tuple[str, int, str]) -> str:
    """A cProfile entry as a reader knows it: ``torch._C._nn.linear``, ``optim/adam.py:step``."""
    file, _, name = key
    if file == "~":  # a built-in: most of torch's kernels are reached through these
        return name.removeprefix("<built-in method ").removeprefix("<method ").rstrip(">")
    return f"{Path(file).parent.name}/{Path(file).name}:{name}"


def profiled(run, task: Task, seed: int, budget: int, top: int = 12) -> dict[str, Any]:
    """One run under cProfile, after a short one outside it: its wall time and the ``top``
    functions by self time."""
    import cProfile
    import pstats

    run(task, seed, min(budget, 1_000))  # imports and first calls are not the run's cost
    profiler = cProfile.Profile()
    profiler.enable()
    result = run(task, seed, budget)
    profiler.disable()
    stats = pstats.Stats(profiler).stats
    total = sum(entry[2] for entry in stats.values())
    rows = sorted(((key, entry[1], entry[2]) for key, entry in stats.items()),
                  key=lambda row: -row[2])[:top]
    return {"wall_s": result["wall_s"], "profiled_s": total,
            "top": [{"function": _function_name(key), "calls": calls, "self_s": self_s}
                    for key, calls, self_s in rows]}


def worker(job: dict[str, Any]) -> dict[str, Any]:
    _prepare_process()
    if job["kind"] == "env_rate":
        return env_rate(job["env_id"], job["n_envs"], job["steps"])
    task = TASKS[job["task"]]
    run = run_rlcourse if job["library"] == "rlcourse" else run_sb3
    if job["kind"] == "profile":
        return profiled(run, task, job["seed"], job["budget"])
    return run(task, job["seed"], job["budget"])


# ---- the parent: run every job in its own subprocess --------------------------------------------


def child_env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", RLCOURSE_PROGRESS="0")
    # The repository root, so `-m benchmarks.agents` imports from any working directory.
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(report.ROOT),
                                                      env.get("PYTHONPATH", "")]))
    return env


def spawn(job: dict[str, Any], timeout: float) -> dict[str, Any]:
    """Run one job in a fresh interpreter; its result, or ``{"error": ...}`` saying what failed."""
    with tempfile.TemporaryDirectory(prefix="rlcourse-bench-") as tmp:
        out = Path(tmp) / "result.json"
        command = [sys.executable, "-m", "benchmarks.agents", "--job", json.dumps(job),
                   "--out", str(out)]
        try:
            done = subprocess.run(command, env=child_env(), capture_output=True, text=True,
                                  timeout=timeout, cwd=report.ROOT)
        except subprocess.TimeoutExpired:
            return {"error": f"did not finish within {timeout:g} s"}
        if out.is_file():
            return json.loads(out.read_text(encoding="utf-8"))
        lines = [ln for ln in done.stderr.strip().splitlines() if ln.strip()]
        return {"error": f"crashed (exit {done.returncode}): "
                         + (lines[-1] if lines else "no message"),
                "stderr": done.stderr[-4000:]}


def _describe(result: dict[str, Any], task: Task) -> str:
    if result.get("error"):
        return "FAILED: " + result["error"]
    n = report.run_numbers(result, task.threshold)
    ttt = n["time_to_threshold_s"]
    # CPU time next to wall time shows how much other processes slowed this run.
    return (f"{n['wall_s']:.1f} s (CPU {result['cpu_s']:.1f} s), "
            f"{n['steps_per_s']:,.0f} steps/s, final return {n['final_return']:.1f}, threshold "
            + ("never reached" if ttt == report.NEVER else f"at {ttt:.1f} s"))


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks",
                                     description="rlcourse's agents against Stable-Baselines3.")
    parser.add_argument("--seeds", type=int, default=10, help="seeds 0 … N-1 (default 10)")
    parser.add_argument("--tasks", default=",".join(TASKS),
                        help=f"comma-separated, from {','.join(TASKS)} (default: all)")
    parser.add_argument("--libraries", default="rlcourse,sb3",
                        help="comma-separated, from rlcourse,sb3 (default: both)")
    parser.add_argument("--budget-scale", type=float, default=1.0,
                        help="multiply every step budget (e.g. 0.1 for a quick check)")
    parser.add_argument("--no-env-rates", action="store_true",
                        help="skip the raw env step rates")
    parser.add_argument("--timeout", type=float, default=3600, help="seconds per run")
    parser.add_argument("--merge", action="store_true",
                        help="keep the saved results of every task not run now (same seeds)")
    parser.add_argument("--results", type=Path,
                        help="folder for agents.json (default benchmarks/results; for a run "
                             "with --budget-scale other than 1, a temporary folder)")
    parser.add_argument("--appendix", type=Path,
                        help="the page to regenerate (default book/appendix_speed.md; for a "
                             "reduced run, appendix_speed.md in the results folder)")
    parser.add_argument("--job", help=argparse.SUPPRESS)  # internal: run one job (a subprocess)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.tasks = [t for t in args.tasks.split(",") if t]
    args.libraries = [lib for lib in args.libraries.split(",") if lib]
    unknown = ([t for t in args.tasks if t not in TASKS]
               + [lib for lib in args.libraries if lib not in report.LIBRARY_NAMES])
    if unknown:
        parser.error(f"unknown task or library: {', '.join(unknown)}")
    if args.seeds < 1 or args.budget_scale <= 0:
        parser.error("--seeds must be >= 1 and --budget-scale > 0")
    # A reduced run checks the harness: it must not replace the saved results or the book's page.
    full = args.budget_scale == 1
    if args.results is None:
        args.results = report.RESULTS if full else Path(tempfile.gettempdir()) / "rlcourse-bench"
    if args.appendix is None:
        args.appendix = report.APPENDIX if full else args.results / "appendix_speed.md"
    return args


def merged_with(saved: dict[str, Any], results: dict[str, Any], tasks: list[str], *,
                keep_env_rates: bool) -> dict[str, Any]:
    """``results`` (about to be filled with ``tasks``) starting from the saved runs of every
    other task; the command line says both runs, and when the kept ones were measured
    (``main`` puts the tasks in ``TASKS``' order)."""
    kept = {k: v for k, v in saved["tasks"].items() if k not in tasks}
    before = saved["machine"]
    when = before["date"] + (f", commit {before['commit']}" if before.get("commit") else "")
    return {**results,
            "machine": {**results["machine"],
                        "command": f"{before['command']}` (its runs kept: measured {when}) and "
                                   f"`{results['machine']['command']}"},
            "options": {**results["options"], "tasks": [*kept, *tasks]},
            "tasks": kept, "runs": [r for r in saved["runs"] if r["task"] in kept],
            "env_rates": saved.get("env_rates", []) if keep_env_rates else []}


def in_task_order(results: dict[str, Any]) -> None:
    """Put the tasks of ``results`` in the order ``TASKS`` defines them, in place: a merged run
    (``--merge``) adds the tasks it ran after the ones it kept."""
    results["tasks"] = {k: results["tasks"][k] for k in TASKS if k in results["tasks"]}
    results["options"]["tasks"] = list(results["tasks"])


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.job:  # we are the subprocess of one run
        job = json.loads(args.job)
        try:
            result = worker(job)
        except Unavailable as error:
            result = {"error": str(error)}
        args.out.write_text(json.dumps(result), encoding="utf-8")
        return 0

    meta = report.machine(" ".join(["python -m benchmarks", *sys.argv[1:]]))
    seeds = list(range(args.seeds))
    results: dict[str, Any] = {
        "kind": "agents", "machine": meta, "seeds": seeds, "libraries": args.libraries,
        "options": {"budget_scale": args.budget_scale, "tasks": args.tasks,
                    "eval_episodes": EVAL_EPISODES, "window": stats.WINDOW,
                    "episode_statistics": "RecordEpisodeStatistics"},
        "tasks": {}, "runs": [], "env_rates": [],
    }
    saved = report.load("agents", args.results) if args.merge else None
    if saved is not None:
        if saved["seeds"] != seeds:
            raise SystemExit(f"--merge: the saved results have seeds {saved['seeds']}, this run "
                             f"{seeds}; a table of both would compare unlike numbers")
        results = merged_with(saved, results, args.tasks, keep_env_rates=args.no_env_rates)
    print(report.describe_run(meta, report.agents_run_facts(results)), flush=True)

    if not args.no_env_rates:
        for env_id, n_envs, target in ENV_RATES:
            steps = max(2_000, round(50_000 * min(1.0, args.budget_scale)))
            got = spawn({"kind": "env_rate", "env_id": env_id, "n_envs": n_envs,
                         "steps": steps}, args.timeout)
            how = "single env" if n_envs == 1 else f"rollout collector × {n_envs}"
            results["env_rates"].append({"env_id": env_id, "how": how, "target": target, **got})
            print(f"env rate {env_id} ({how}): " + (f"FAILED: {got['error']}" if got.get("error")
                  else f"{got['steps_per_s']:,.0f} steps/s"), flush=True)

    jobs = [(name, seed, lib) for name in args.tasks for seed in seeds for lib in args.libraries]
    histories = []  # per-episode returns of every run: regenerated by each run, not committed
    for i, (name, seed, lib) in enumerate(jobs, 1):
        task = TASKS[name]
        budget = max(1, round(task.budget * args.budget_scale))
        results["tasks"][name] = {**asdict(task), "budget": budget}
        got = spawn({"kind": "train", "task": name, "library": lib, "seed": seed,
                     "budget": budget}, args.timeout)
        key = {"task": name, "library": lib, "seed": seed}
        run, history = report.summarize_run({**key, "budget": budget, **got}, task.threshold)
        results["runs"].append(run)
        if history is not None:
            histories.append({**key, "history": history})
        print(f"[{i}/{len(jobs)}] {task.title}, {report.LIBRARY_NAMES[lib]}, seed {seed}: "
              + _describe(run, task), flush=True)

    in_task_order(results)
    print()
    print(report.agents_markdown(results))
    path = report.save(results, "agents", args.results)
    raw = report.save({"histories": histories}, report.HISTORIES, args.results)
    page = report.write_appendix(args.results, args.appendix)
    print(f"\nresults: {path}\nhistories: {raw}\nappendix: {page}")
    failed = [r for r in results["runs"] + results["env_rates"] if r.get("error")]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
