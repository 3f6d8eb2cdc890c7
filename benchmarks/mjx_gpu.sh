#!/usr/bin/env bash
# MJX on one GPU against mujoco.rollout on all of the host's cores (issue 26), in one call on the lent machine.
# Run from the repo root, carrying .whl: the cp312 wheels of mujoco 4.1.0, mujoco-core 4.1.0, mujoco-mjx 4.1.0,
# trimesh 5.2.5, glfw 2.11.1 and pyopengl 4.0.0 (the machine has JAX, SciPy, absl and etils):
#   python -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#     --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
#     --platform manylinux2014_x86_64 -d .whl mujoco==4.1.0 mujoco-core==4.1.0 mujoco-mjx==4.1.0 \
#     trimesh==5.2.5 glfw==2.11.1 pyopengl==4.0.0
# Writes to $OUT: sim_gpu.json (benchmarks/bench_sim.py: env-steps/s and physics steps/s of mujoco_rollout on all
# cores and of each MJX configuration, per batch; rewritten after every batch, so a cut run keeps what it
# finished), sim_gpu.log, nvidia_smi.txt; with EXECUTE=1 also execute_gpu.json (open-loop task executions on
# MJX against C MuJoCo, bench_execute.py --mjx).
# Environment: BATCHES (default "16384 4096 1024": the aim's batch first, so a run cut short by the time limit
# has measured it; each batch compiles its own programs, about a minute each on a CPU), CONFIGS (default "default fast"; see bench_sim.py),
# LEGACY (batches of the pre-issue-26 MJX setup, default "1024"), REPEATS (default 5), EXECUTE (default 0),
# EXEC_BATCH (default 64), PY (default python3), SKIP_INSTALL=1 (use the installed packages: a CPU check here),
# SIM_TIMEOUT (seconds for bench_sim, default 540), NOTE (kept in the record).
set -u
: "${OUT:?OUT must name the folder the records go to (the lent machine sets it)}"
PY=${PY:-python3}
if [ "${SKIP_INSTALL:-0}" != 1 ]; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl || exit 1
  export PYTHONPATH=/tmp/site:$PWD
else
  export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
fi
export MUJOCO_GL=egl PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
# the command may start pinned to one core (device_session.sh, 2026-12-14): widen to all before timing rollout
NALL=$("$PY" -c "import os; print(os.cpu_count())")
taskset -a -p -c "0-$((NALL - 1))" $$ > /dev/null 2>&1 || echo "taskset -p failed"
NCPU=$("$PY" -c "import os; print(len(os.sched_getaffinity(0)))")
echo "cores $NCPU of $NALL"
nvidia-smi > "$OUT/nvidia_smi.txt" 2>&1 || echo "no nvidia-smi" > "$OUT/nvidia_smi.txt"
# SIM_TIMEOUT (default 540 s) ends bench_sim inside the lent machine's 600 s a command, so this script still
# prints its summary; the JSON holds every batch finished by then
# shellcheck disable=SC2086  # the lists split into arguments
timeout "${SIM_TIMEOUT:-540}" "$PY" benchmarks/bench_sim.py --stepping-only --batches ${BATCHES:-16384 4096 1024} --mjx-configs ${CONFIGS:-default fast} \
  --legacy-batches ${LEGACY-1024} --nthread "$NCPU" --repeats "${REPEATS:-5}" --out-dir "$OUT" --name sim_gpu \
  --note "${NOTE:-mjx_gpu.sh}" > "$OUT/sim_gpu.log" 2>&1
echo "bench_sim rc $?"
grep -E "batch [0-9]+:|speed" "$OUT/sim_gpu.log" | tail -n 30
if [ "${EXECUTE:-0}" = 1 ]; then
  "$PY" benchmarks/bench_execute.py --batch "${EXEC_BATCH:-64}" --repeats 2 --tasks pick_mug --mjx --out-dir "$OUT" \
    --name execute_gpu > "$OUT/execute_gpu.log" 2>&1
  echo "bench_execute rc $?"
  tail -n 12 "$OUT/execute_gpu.log"
fi
