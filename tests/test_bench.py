"""The SUMO benchmark runs end to end on a short sqm_w2 run and prints its ratios (figures, not asserted)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from processes import session_state
from sim_bridge.bench import main

REPO = Path(__file__).resolve().parent.parent


def test_streaming_benchmark_prints_every_ratio(capsys) -> None:
    assert main(["--duration", "10", "--warmup", "5", "--repeats", "1", "--no-closed-loop", "--no-ssm-variant"]) == 0
    out = capsys.readouterr().out
    for variant in ("sumo", "stream", "subscribe"):
        assert f"  {variant} " in out
    assert "streaming / SUMO alone" in out and "of which the subscriptions" in out
    rows = int(out.split("frame rows streamed")[0].rsplit(";", 1)[1])
    assert rows > 0


def test_closed_loop_benchmark_without_a_prediction_tick_says_so(capsys) -> None:
    """A run shorter than a vehicle's 3 s history predicts no tick: its figures were a TypeError (no latency)."""
    assert main(["--duration", "1", "--warmup", "0", "--repeats", "1", "--no-ssm-variant",
                 "--loop-predictors", "cv"]) == 0
    out = capsys.readouterr().out
    assert "0 ticks" in out and "no prediction tick in the measured steps, so no closed-loop figure" in out


def test_pipelining_is_not_compared_when_the_worker_took_no_tick(capsys) -> None:
    """6 s of constant velocity end before a worker process spawned with the run is ready (``loop_pipelined_cold``):
    that loop is the inline one plus the worker's start-up. ``loop_pipelined``'s worker, started before the run as
    the CLI's is, predicts. And where a worker took no tick, the bench printed a negative
    "pipelining saves … % wall"."""
    assert main(["--duration", "6", "--warmup", "5", "--repeats", "1", "--no-ssm-variant", "--loop-predictors", "cv",
                 "--pipeline-variant", "process", "--cold-worker-variant"]) == 0
    out = capsys.readouterr().out
    cold = out.split("with the worker spawned by the observer")[1]
    assert "the worker never started" in cold
    started = out.split("with the prediction worker process")[1].split(cold)[0]
    assert "the worker predicted" in started and "never started" not in started
    from sim_bridge.bench import pipelining_saving
    walls = {"loop": 10.0, "loop_pipelined": 6.0}
    none = [{"ticks_in_worker": 0, "ticks": 60, "ticks_failed": 0}]
    assert pipelining_saving(walls, none) == ("pipelining not compared: the worker took no tick in 1 of 1 repeat(s) "
                                              "(a longer --duration gives it time to start)")
    runs = [{"ticks_in_worker": 75, "ticks": 100, "ticks_failed": 0}, {"ticks_in_worker": 70, "ticks": 100,
                                                                       "ticks_failed": 0}]
    assert pipelining_saving(walls, runs) == "pipelining saves 40 % wall"
    runs[1]["ticks_in_worker"] = 20                  # a repeat mostly predicted inline
    assert pipelining_saving(walls, runs).startswith("pipelining not compared: the worker took under 50 % of the "
                                                     "ticks in 1 of 2 repeat(s)")


def test_closed_loop_benchmark_times_the_jit_variant(capsys) -> None:
    """``--jit-variant``: the loop with TorchScript-traced models, traced once before the timed runs."""
    assert main(["--duration", "4", "--warmup", "2", "--repeats", "1", "--no-ssm-variant", "--pipeline-variant", "off",
                 "--jit-variant"]) == 0
    out = capsys.readouterr().out
    assert "repeat 1/1 loop_jit" in out and "with TorchScript-traced models (--jit): wall" in out
    assert "TorchScript trace time (once per process, before the timed runs): lagat" in out


def test_forward_benchmark_times_the_variants_on_recorded_ticks(capsys) -> None:
    """``sim_bridge.forward_bench``: ticks recorded from a short run by the loop's own scene code, then eager and
    the traced model timed on them; the trace's outputs are eager's, exactly."""
    from sim_bridge import forward_bench
    assert forward_bench.main(["--ticks", "4", "--warmup", "5", "--repeats", "1", "--variants", "jit"]) == 0
    out = capsys.readouterr().out
    assert "sqm_w2 seed 1: 4 ticks after a 5 s warm-up" in out
    lines = {line.split()[0]: line for line in out.splitlines() if line.startswith("  ")}
    assert set(lines) == {"eager", "jit"} and "max |diff| means 0.0e+00 m, all parameters 0.0e+00" in lines["jit"]
    with pytest.raises(SystemExit):
        forward_bench.main(["--variants", "gpu"])
    assert "--variants 'gpu': choose from eager, no_grad, jit, compile" in capsys.readouterr().err


def test_forward_benchmark_times_blocks_of_ticks_and_says_where_a_pass_spends_its_time(capsys) -> None:
    """``--tick-group 3`` on 5 ticks: blocks of 3 and 2 as the loop makes them, timed per tick; ``--profile``'s
    parts (BiLSTM, the rest of the encoder, both GAT layers, the heads, the rest) sum to its pass."""
    from sim_bridge import forward_bench
    assert forward_bench.main(["--ticks", "5", "--warmup", "5", "--repeats", "1", "--variants", "eager",
                               "--tick-group", "3", "--profile"]) == 0
    out = capsys.readouterr().out
    assert "blocks of 3 tick(s) per pass" in out
    parts = {line[:50].strip(): float(line[50:].split("%")[0]) for line in out.split("spends its time")[1].splitlines()
             if line.startswith("  ")}
    assert list(parts) == ["BiLSTM", "encoder projection", "GAT layer 1", "GAT layer 2", "heads",
                           "the rest (graph edges, normalisation, outputs)"]
    assert all(v >= 0 for v in list(parts.values())[:-1]) and sum(parts.values()) == pytest.approx(100, abs=0.5)


def test_env_benchmark_does_not_time_the_processes_first_env(monkeypatch, capsys) -> None:
    """The first env of a process pays its imports and libsumo's first start (~0.6 s in its first reset):
    an untimed pass goes first, so no variant's figures carry it (a fake bench_variant: the first call is slow)."""
    from sim_bridge import env_bench

    calls: list[str] = []

    def fake(predictor, checkpoint, steps, seed, env_options):
        calls.append(predictor)
        slow = len(calls) == 1
        return {"predictor": predictor, "steps": steps, "episodes": 1, "steps_per_s_wall": 1.0 if slow else 100.0,
                "steps_per_s_cpu": 100.0, "steps_per_s_with_resets": 100.0, "cpu_with_resets": 100.0,
                "reset_s": 9.0 if slow else 0.02, "forecast_share": 0.5, "returns": [], "outcomes": {}}

    monkeypatch.setattr(env_bench, "bench_variant", fake)
    assert env_bench.main(["--predictors", "cv,none", "--repeats", "1", "--steps", "3"]) == 0
    out = capsys.readouterr().out
    rows = {line.split("|")[0].strip(): line.split("|") for line in out.splitlines() if line.count("|") == 6}
    for name in ("cv", "none"):
        assert float(rows[name][1]) == 100.0 and float(rows[name][4]) == 0.02


def test_env_benchmark_takes_the_predictor_values_of_the_env_and_run(monkeypatch, capsys) -> None:
    """``LABEL=CHECKPOINT`` and ``LABEL=module.path:attribute`` (as sim_bridge.run takes them) are benchmarked
    under their labels with forecasts; the env takes a labelled checkpoint too (both were refused)."""
    from pathlib import Path

    from sim_bridge import env_bench
    from sim_bridge.envs.merge_zone import MergeZoneEnv
    repo = Path(__file__).resolve().parent.parent
    monkeypatch.chdir(repo)                       # examples.damped_cv is imported from the working directory
    ref = "results/reference/lagat_finetuned.pt"
    env = MergeZoneEnv(predictor=f"ttc={ref}")    # loads the predictor; SUMO starts only on reset
    assert [p.name for p in env.predictors] == ["ttc"] and env.predictors[0].model.config.kind == "lagat"
    env.close()
    argv = ["--predictors", f"damped=examples.damped_cv:DampedCV,ttc={ref}", "--steps", "3", "--repeats", "1",
            "--warmup", "5"]
    assert env_bench.main(argv) == 0
    out = capsys.readouterr().out
    rows = {line.split("|")[0].strip(): line.split("|") for line in out.splitlines() if line.count("|") == 6}
    assert set(rows) == {"predictor", "damped", "ttc"}
    assert all(float(rows[name][6]) > 0 for name in ("damped", "ttc"))     # forecasts were made


# Run a CLI and stop it when torch is first imported, writing what libgomp (loaded with torch) will read.
TORCH_IMPORT_PROBE = """
import os, runpy, sys
class Probe:
    def find_spec(self, name, path=None, target=None):
        if name == "torch":
            with open(os.environ["PROBE_OUT"], "w") as f:
                f.write(os.environ.get("OMP_WAIT_POLICY", "unset"))
            raise SystemExit(0)
sys.meta_path.insert(0, Probe())
sys.argv = sys.argv[1:]
runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
"""


@pytest.mark.parametrize("cli, args, policy", [
    ("sim_bridge.bench", ["--threads-variant", "2"], "PASSIVE"),
    ("sim_bridge.bench", ["--threads", "2"], "PASSIVE"),
    ("sim_bridge.env_bench", ["--torch-threads", "2", "--predictors", "cv"], "PASSIVE"),
    ("lagat.train", ["pretrain", "--data", "x.csv", "--threads", "2"], "PASSIVE"),
    ("lagat.train", ["pretrain", "--data", "x.csv", "--threads=1"], "unset"),
    ("lagat.evaluate", ["--checkpoint", "x.pt", "--data", "x.csv", "--threads", "2"], "PASSIVE"),
    ("lagat.reproduce", ["--quick", "--threads", "2"], "PASSIVE"),
    ("lagat.bench", ["train", "--threads", "2"], "PASSIVE"),
    ("lagat.train_bench", ["--threads", "2"], "PASSIVE"),
])
def test_clis_with_more_threads_let_idle_openmp_threads_sleep(tmp_path: Path, cli: str, args: list[str],
                                                              policy: str) -> None:
    """libgomp spins ~300,000 turns at every wait unless OMP_WAIT_POLICY=PASSIVE is set when torch loads (it reads
    it once): the benchmarks set their threads after torch had loaded, so their > 1 thread variants spun (on two
    shared cores, 6-9x slower in sim_bridge.run), and lagat.train / evaluate / reproduce / train_bench load torch
    at their top (lagat.train --threads 2 on the NGSIM sample: 3.8-36 s per epoch, 0.2-1.3 s with it set, the same
    losses). Each CLI must set it before its first torch import; one thread has no pool to set it for."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OMP_", "GOMP_"))}
    out = tmp_path / "policy"
    proc = subprocess.run([sys.executable, "-c", TORCH_IMPORT_PROBE, cli, *args], cwd=REPO, capture_output=True,
                          text=True, env={**env, "PROBE_OUT": str(out)}, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert out.read_text() == policy


def _ctrl_c(argv: list[str], after: str, tmp_path, delay_s: float = 0.5) -> tuple[int, str, str]:
    """Run ``python -m ARGV`` in its own session and process group, send the group SIGINT (as a terminal's Ctrl-C
    does) ``delay_s`` after a line containing ``after`` (stdout and stderr together) or, for ``after`` =
    ``glob:PATTERN``, after a file matching PATTERN under ``tmp_path`` (its ``TMPDIR``) appeared, and return (exit
    code, the output read after the signal, the session's state: "gone" when no process of it is left)."""
    import os
    import signal
    import subprocess
    import sys
    import time
    proc = subprocess.Popen([sys.executable, "-m", *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True, env={**os.environ, "TMPDIR": str(tmp_path)})
    try:
        if after.startswith("glob:"):
            deadline = time.time() + 120
            while not list(tmp_path.glob(after.removeprefix("glob:"))):
                assert proc.poll() is None and time.time() < deadline, f"no {after!r}: {proc.stdout.read()}"
                time.sleep(0.1)
        else:
            while after not in (line := proc.stdout.readline()):
                assert line, f"ended before {after!r}"
        time.sleep(delay_s)
        os.killpg(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        proc.kill()
    return proc.returncode, out, session_state(proc.pid)


def test_bench_stops_on_ctrl_c_in_one_line_also_in_the_closed_loop(tmp_path) -> None:
    """Ctrl-C in the closed-loop variant was kept by ``run`` as a partial run and timed as a whole one (the
    medians printed, exit 0); elsewhere it was a traceback. Now one line, exit 130, no temporary folder left (the
    stopped run's own notes may come before it)."""
    rc, out, group = _ctrl_c(["sim_bridge.bench", "--duration", "100", "--warmup", "5", "--repeats", "1",
                              "--no-ssm-variant", "--pipeline-variant", "off"], " subscribe ", tmp_path)
    assert rc == 130 and "Traceback" not in out and "real-time factor" not in out, out
    assert out.strip().splitlines()[-1] == \
        "interrupted (Ctrl-C): the 3 timed run(s) above are complete; no medians or ratios computed", out
    assert group == "gone" and not list(tmp_path.glob("lagat-bench-*"))


def test_sweep_bench_stops_on_ctrl_c_in_one_line(tmp_path) -> None:
    """Ctrl-C was ``SweepInterrupted``'s traceback (exit 1); now one line, exit 130, the run under way stopped
    and the temporary sweep folder removed."""
    rc, out, group = _ctrl_c(["sim_bridge.sweep_bench", "--runs", "2", "--workers", "1", "--duration", "60"],
                             "glob:sweep_bench_*/*/provenance.json", tmp_path, delay_s=1.0)   # a run started
    assert rc == 130 and "Traceback" not in out, out
    assert out.strip().splitlines()[-1] == "interrupted (Ctrl-C): nothing measured", out
    assert group == "gone" and not list(tmp_path.glob("sweep_bench_*"))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_sweep_bench_stops_on_a_signal_to_its_process_alone(tmp_path, signum: int) -> None:
    """``kill -INT PID`` (not the group): the run under way never got it, so the sweep waited for it to finish
    before its one line (15.6 s after the SIGINT with a 300 s run, 2.8 s now). Now the sweep passes it on: the run
    stops as a partial run within seconds, one line, exit 130, no process of the benchmark left and no temporary
    folder. A 900 s run: about a minute of wall to wait for (63 s measured). ``kill PID`` (SIGTERM) ended the
    benchmark alone, at once, and its run went on to its end, orphaned: now it is passed on too (the run ends at
    once), one line naming it, exit 143 (128 + 15, as the shell reports a CLI that SIGTERM ends)."""
    import time
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.sweep_bench", "--runs", "2", "--workers", "1",
                             "--duration", "900"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, env={**os.environ, "TMPDIR": str(tmp_path)})
    try:
        deadline = time.time() + 120
        while not list(tmp_path.glob("sweep_bench_*/*/provenance.json")) and time.time() < deadline:
            time.sleep(0.1)                            # the first run is starting SUMO
        time.sleep(2.0)
        os.kill(proc.pid, signum)
        t = time.perf_counter()
        out, _ = proc.communicate(timeout=180)
        waited = time.perf_counter() - t
    finally:
        proc.kill()
    name = "Ctrl-C" if signum == signal.SIGINT else "SIGTERM"
    assert proc.returncode == 128 + signum and "Traceback" not in out, (proc.returncode, out)
    assert out.strip().splitlines()[-1] == f"interrupted ({name}): nothing measured", out
    assert waited < 12, f"{waited:.0f} s after the signal: the run under way was not stopped"
    assert session_state(proc.pid) == "gone" and not list(tmp_path.glob("sweep_bench_*"))
