#!/usr/bin/env bash
# One device call that runs the GPU benchmarks one after another, each under its own time
# limit, writing JSON lines and stderr per step into $OUT (or ./gpu_out). Usage:
#   OUT=dir bash experiments/gpu_suite.sh [step ...]     (default: every step)
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
PY=${PY:-python3}
# Profiled steps run with XLA's command buffers off: a command buffer is one profiler event for all
# the kernels it holds, which hides the ops behind it.
NOCB="--xla_gpu_enable_command_buffer="
step() {  # name, seconds, command...
  local name=$1 limit=$2; shift 2
  echo "== $name (limit ${limit}s) $(date -u +%H:%M:%S)" | tee -a "$OUT/suite.txt"
  local t0=$(date +%s)
  timeout "$limit" "$@" > "$OUT/$name.jsonl" 2> "$OUT/$name.err"
  echo "   rc=$? in $(( $(date +%s) - t0 ))s" | tee -a "$OUT/suite.txt"
  tail -3 "$OUT/$name.err" | sed 's/^/   /'
}
want() { [ $# -eq 0 ] && return 0; local s; for s in "${STEPS[@]}"; do [ "$s" = "$1" ] && return 0; done; return 1; }
STEPS=("$@")
has() { [ ${#STEPS[@]} -eq 0 ] && return 0; want "$1"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
$PY -c "import jax; print(jax.__version__, jax.devices())" >> "$OUT/gpu.txt" 2>&1
cat "$OUT/gpu.txt"
has sim && step sim 170 $PY experiments/bench_sim.py --sizes 25,50,100 --batches 1,64,1024 --methods gauss_seidel --frames 2 --max-particles 0
# The colour update as a scatter (the default) against the gather, with each program's top ops.
has gather && XLA_FLAGS=$NOCB step gather 150 $PY experiments/bench_sim.py --sizes 25,100 --batches 1,1024 --methods gauss_seidel --color-update gather --frames 2 --max-particles 0 --profile
# The Pallas kernels' equality tests run on the GPU too (compiled by Triton there, against XLA on the
# same GPU; pytest travels as a wheel in .whl). One process: `-o addopts=` drops pyproject's
# pytest-xdist options (parallel workers would each take the GPU's memory), so xdist need not travel.
has gpu_tests && step gpu_tests ${GPU_TESTS_LIMIT:-150} $PY -m pytest -q -o addopts= -p no:cacheprovider ${GPU_TESTS_FILES:-tests/sim/test_gs_kernel.py tests/models/test_pointnet2.py} -k "${GPU_TESTS_K:-kernel or fps}"
# The fused GNS edge update (models/edge_kernel.py) compiled by Triton against its references.
has gpu_tests_edge && step gpu_tests_edge ${GPU_TESTS_EDGE_LIMIT:-90} $PY -m pytest -q -o addopts= -p no:cacheprovider tests/models/test_edge_kernel.py
# The CUDA sweep (SolverConfig.color_update="cuda": nvcc builds it on first use) against the XLA sweep, on the GPU.
has gpu_tests_cuda && step gpu_tests_cuda ${GPU_TESTS_CUDA_LIMIT:-120} $PY -m pytest -q -o addopts= -p no:cacheprovider tests/sim/test_cuda_sweep.py
has gpu_tests_coalesced && step gpu_tests_coalesced 100 $PY -m pytest -q -o addopts= -p no:cacheprovider tests/sim/test_coalesced.py
# The particle-major batched sweep against the scatter (and the kernel), each program's top ops.
has coalesced && XLA_FLAGS=$NOCB step coalesced ${COALESCED_LIMIT:-200} $PY experiments/bench_sim.py --sizes ${COALESCED_SIZES:-25,100} --batches ${COALESCED_BATCHES:-64,1024} --methods gauss_seidel --color-update ${COALESCED_UPDATES:-scatter,coalesced} --frames 2 --max-particles 0 --profile
# The whole Gauss-Seidel sweep as one Pallas (Triton) kernel per scene, two chunk shapes, profiled.
has kernel && XLA_FLAGS=$NOCB step kernel 150 $PY experiments/bench_sim.py --sizes 25,100 --batches 1,64,1024 --methods gauss_seidel --color-update kernel --frames 2 --max-particles 0 --profile
has kernel_w8 && step kernel_w8 100 $PY experiments/bench_sim.py --sizes 25,100 --batches 1,1024 --methods gauss_seidel --color-update kernel --kernel-rows 2048 --kernel-warps 8 --frames 2 --max-particles 0
has kernel_r256 && step kernel_r256 100 $PY experiments/bench_sim.py --sizes 25,100 --batches 1,1024 --methods gauss_seidel --color-update kernel --kernel-rows 256 --kernel-warps 2 --frames 2 --max-particles 0
has sim_profile && XLA_FLAGS=$NOCB step sim_profile 120 $PY experiments/bench_sim.py --sizes 25,100 --batches 1,1024 --methods gauss_seidel --frames 2 --max-particles 0 --profile
has unroll && step unroll 70 $PY experiments/bench_sim.py --sizes 25,100 --batches 1,1024 --methods gauss_seidel --color-unroll 64 --frames 2 --max-particles 0
# The scatter sweep (the default colour update) beside the same rows of an older package (BASE, a folder holding an
# exported vhr_jax/), one process each: the colour scatter's unique-index promise against none.
if has sim_base; then
  step sim_now ${SIM_BASE_LIMIT:-120} $PY experiments/bench_sim.py --sizes ${SIM_BASE_SIZES:-25,100} --batches ${SIM_BASE_BATCHES:-1,1024} --methods gauss_seidel --color-update ${SIM_BASE_UPDATES:-scatter} --frames 2 --max-particles 0
  if [ -n "${BASE:-}" ] && [ -d "$BASE/vhr_jax" ]; then
    PYTHONPATH="$BASE:${PYTHONPATH:-}" step sim_base ${SIM_BASE_LIMIT:-120} $PY experiments/bench_sim.py --sizes ${SIM_BASE_SIZES:-25,100} --batches ${SIM_BASE_BATCHES:-1,1024} --methods gauss_seidel --color-update ${SIM_BASE_UPDATES:-scatter} --frames 2 --max-particles 0
  else
    echo "== sim_base skipped: BASE=${BASE:-} holds no vhr_jax/" | tee -a "$OUT/suite.txt"
  fi
fi
# The folded sweep (cuda_sweep.cu's VHR_SWEEP_FOLD: each row a thread loads projected for every scene of its block)
# beside the default build, then its GPU tests (the bits of one scene a block), each build its own library.
if has sim_fold; then
  FOLD_ARGS=(--sizes ${FOLD_SIZES:-25,50} --batches 1024 --methods gauss_seidel --color-update cuda --frames 2 --max-particles 0 --cuda-threads ${FOLD_THREADS:-32,64,128} --cuda-group ${FOLD_GROUPS:-1,2,4})
  step sim_fold_off ${FOLD_LIMIT:-120} $PY experiments/bench_sim.py "${FOLD_ARGS[@]}" --device-label fold_off
  VHR_JAX_NVCC_FLAGS=-DVHR_SWEEP_FOLD=1 step sim_fold_on ${FOLD_LIMIT:-120} $PY experiments/bench_sim.py "${FOLD_ARGS[@]}" --device-label fold_on
  VHR_JAX_NVCC_FLAGS=-DVHR_SWEEP_FOLD=1 step gpu_tests_fold 150 $PY -m pytest -q -o addopts= -p no:cacheprovider tests/sim/test_cuda_sweep.py -k "equals_the_xla_sweep or folded"
fi
has jacobi && step jacobi 40 $PY experiments/bench_sim.py --sizes 100 --batches 1024 --methods jacobi --frames 2 --max-particles 0
has observe && step observe 70 $PY experiments/bench_observe.py --batches 1,256
has validate && step validate 90 $PY experiments/validate_physics.py --size 25
has models_gns && step models_gns 240 $PY experiments/bench_models.py --models gns --peer .peers/torch_models --peer-python $PY --peer-args "--tf32 on"
has gns_profile && XLA_FLAGS=$NOCB step gns_profile 120 $PY experiments/bench_models.py --models gns --sizes dressing --batches 1,8 --modes infer_model,train --profile
# PointNet++ with FPS as one kernel per cloud (the fps rows time the loop and the kernel).
has pn2_kernel && step pn2_kernel ${PN2_LIMIT:-120} $PY experiments/bench_models.py --models pointnet2 --sizes dressing,bathing --batches 1,8 --modes infer,fps,train --fps-method kernel
has models_pn2 && step models_pn2 200 $PY experiments/bench_models.py --models pointnet2 --fps-method ${FPS_METHOD:-kernel} --peer .peers/torch_models --peer-python $PY --peer-args "--tf32 on"
# What the full steps above did not reach in their limits (each of our programs compiles 7-22 s):
# training at batch 8 and the smaller inputs, beside the peer (which runs first, ~30 s).
has models_rest && VHR_JAX_GPU_AUTOTUNE=1 step models_rest ${MODELS_REST_LIMIT:-300} $PY experiments/bench_models.py --models gns,pointnet2 --fps-method kernel --sizes ${MODELS_REST_SIZES:-dressing,bathing,primitive} --batches 8 --modes infer_model,infer,train --peer .peers/torch_models --peer-python $PY --peer-batches 8 --peer-args "--tf32 on"
# The GNS beside the peer with XLA's autotuner on, in float32 and bfloat16.
has models_gns_autotune && VHR_JAX_GPU_AUTOTUNE=1 step models_gns_autotune 240 $PY experiments/bench_models.py --models gns --gns-dtype float32,bfloat16 --peer .peers/torch_models --peer-python $PY --peer-args "--tf32 on"
# task_stats in two steps (on a GPU every trajectory is observed inside the statistics pass).
has tasks && step tasks 220 $PY experiments/task_stats.py --tasks dressing --trajectories 50 --out "$OUT"
# The same 50 dressing trajectories at fewer substeps (40 is the default): do the labels hold?
has tasks_substeps && step tasks_substeps 220 $PY experiments/task_stats.py --tasks dressing --trajectories 50 --substeps ${TASK_SUBSTEPS:-20} --out "$OUT/substeps"
has tasks_dish && step tasks_dish 150 $PY experiments/task_stats.py --tasks dish_washing --trajectories ${DISH_TRAJ:-50} --out "$OUT"
has tasks_other && step tasks_other 220 $PY experiments/task_stats.py --tasks bathing,dish_washing,primitive_shapes --trajectories 50 --out "$OUT"
# The training stream with the kernel sweep, and the models with XLA's autotuner on and with cuBLAS
# instead of Triton GEMMs (the autotuner off made the GNS 2.6-3x slower than the first lease's).
has train_coalesced && step train_coalesced ${TRAIN_LIMIT:-200} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-dressing,bathing} --models ${TRAIN_MODELS:-gnn} --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=coalesced
has train_kernel && step train_kernel ${TRAIN_LIMIT:-200} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-dressing,bathing} --models ${TRAIN_MODELS:-gnn} --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=kernel
# Each in float32 and bfloat16 (GNSConfig.dtype), the float32 rows the baseline of the same process.
has gns_autotune && VHR_JAX_GPU_AUTOTUNE=1 step gns_autotune 180 $PY experiments/bench_models.py --models gns --sizes dressing --batches 1,8 --modes infer_model,train --gns-dtype float32,bfloat16
has gns_cublas && XLA_FLAGS="--xla_gpu_autotune_level=0 --xla_gpu_enable_triton_gemm=false" step gns_cublas 150 $PY experiments/bench_models.py --models gns --sizes dressing --batches 1,8 --modes infer_model,train --gns-dtype float32,bfloat16
# XLA's GEMM autotuner on with its fusion autotuner off (native vs Triton emitters for reductions and
# transposes, the suspect of the minutes-long compiles that made vhr_jax turn all autotuning off),
# beside everything off (VHR_JAX_GPU_AUTOTUNE=0; GEMM-only, gemm, is the default): the training stream and the GNS alone (steps autotune_train and
# autotune_gns run the two halves; TRAIN_ARGS: more bench_train.py arguments, e.g. overrides, for both stream rows).
(has autotune_gemm_only || has autotune_train) && VHR_JAX_GPU_AUTOTUNE=0 step train_autotune_off ${TRAIN_LIMIT:-120} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-bathing} --models ${TRAIN_MODELS:-gnn} --envs ${TRAIN_ENVS:-64} --repeats 2 ${TRAIN_ARGS:-}
(has autotune_gemm_only || has autotune_train) && VHR_JAX_GPU_AUTOTUNE=gemm step train_autotune_gemm ${TRAIN_LIMIT:-120} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-bathing} --models ${TRAIN_MODELS:-gnn} --envs ${TRAIN_ENVS:-64} --repeats 2 ${TRAIN_ARGS:-}
(has autotune_gemm_only || has autotune_gns) && VHR_JAX_GPU_AUTOTUNE=gemm step gns_autotune_gemm 150 $PY experiments/bench_models.py --models gns --sizes dressing --batches 1,8 --modes infer_model,train --gns-dtype float32,bfloat16
# The GNS with its edge update fused into one kernel per block of edges beside the XLA ops (the baseline of
# the same process), autotuner on by default; each variant compiles its programs (3-20 s each).
# GNS_EDGE_PEER=1: the PyTorch peer on the same dumped inputs in the same process (batches GNS_EDGE_BATCHES).
EDGE_PEER=(); [ "${GNS_EDGE_PEER:-0}" = 1 ] && EDGE_PEER=(--peer .peers/torch_models --peer-python "$PY" --peer-batches "${GNS_EDGE_BATCHES:-1,8}" --peer-args "--tf32 on")
has gns_edge && VHR_JAX_GPU_AUTOTUNE=${GNS_EDGE_AUTOTUNE:-1} step gns_edge ${GNS_EDGE_LIMIT:-200} $PY experiments/bench_models.py --models gns --sizes ${GNS_EDGE_SIZES:-dressing} --batches ${GNS_EDGE_BATCHES:-1,8} --modes ${GNS_EDGE_MODES:-infer_model,train} --gns-dtype ${GNS_EDGE_DTYPES:-float32} --gns-edge-block xla,kernel --gns-edge-rows ${GNS_EDGE_ROWS:-64,128} --gns-edge-warps ${GNS_EDGE_WARPS:-4} --gns-edge-backward ${GNS_EDGE_BACKWARD:-xla,kernel} --gns-edges-per-point ${GNS_EDGE_EPP:-0} --gns-edge-programs ${GNS_EDGE_PROGRAMS:-0} "${EDGE_PEER[@]}"
# The training stream (generation + GNS training in one program, the default GEMM-only autotuning) with the fused
# edge update beside the XLA edge update, one process each, the XLA row the baseline of the same call.
# TRAIN_EDGE_DTYPE (float32, bfloat16) goes to both; the kernel row skips blocks of padding edges.
if has train_edge; then
  step train_edge_xla ${TRAIN_LIMIT:-200} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-dressing} --models gnn --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=kernel --override model.gns.dtype=${TRAIN_EDGE_DTYPE:-float32}
  step train_edge_kernel ${TRAIN_LIMIT:-200} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-dressing} --models gnn --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=kernel --override model.gns.dtype=${TRAIN_EDGE_DTYPE:-float32} --override model.gns.edge_block=kernel --override model.gns.edge_block_rows=${TRAIN_EDGE_ROWS:-32} --override model.gns.edge_block_backward=${TRAIN_EDGE_BACKWARD:-kernel}
fi
# The kernel row of train_edge with autotuning off (VHR_JAX_GPU_AUTOTUNE=0) and under VHR_JAX_GPU_AUTOTUNE=gemm (GEMM
# autotuning on, fusion autotuner off), then the XLA row under gemm: does the stream compile in time with GEMMs tuned?
# TRAIN_EDGE_GEMM_ROWS picks rows (default all three: kernel_off kernel_gemm xla_gemm).
if has train_edge_gemm; then
  EDGE_OVR=(--override data.color_update=kernel --override model.gns.dtype=${TRAIN_EDGE_DTYPE:-bfloat16})
  KERNEL_OVR=(--override model.gns.edge_block=kernel --override model.gns.edge_block_rows=${TRAIN_EDGE_ROWS:-32} --override model.gns.edge_block_backward=${TRAIN_EDGE_BACKWARD:-kernel})
  [[ " ${TRAIN_EDGE_GEMM_ROWS:-kernel_off kernel_gemm xla_gemm} " == *" kernel_off "* ]] && VHR_JAX_GPU_AUTOTUNE=0 step train_edge_kernel_off ${TRAIN_LIMIT:-170} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-dressing} --models gnn --envs ${TRAIN_ENVS:-256} --repeats 2 "${EDGE_OVR[@]}" "${KERNEL_OVR[@]}"
  [[ " ${TRAIN_EDGE_GEMM_ROWS:-kernel_off kernel_gemm xla_gemm} " == *" kernel_gemm "* ]] && VHR_JAX_GPU_AUTOTUNE=gemm step train_edge_kernel_gemm ${TRAIN_LIMIT:-170} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-dressing} --models gnn --envs ${TRAIN_ENVS:-256} --repeats 2 "${EDGE_OVR[@]}" "${KERNEL_OVR[@]}"
  [[ " ${TRAIN_EDGE_GEMM_ROWS:-kernel_off kernel_gemm xla_gemm} " == *" xla_gemm "* ]] && VHR_JAX_GPU_AUTOTUNE=gemm step train_edge_xla_gemm ${TRAIN_LIMIT:-170} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-dressing} --models gnn --envs ${TRAIN_ENVS:-256} --repeats 2 "${EDGE_OVR[@]}"
fi
# The paper preset's batch edge budget (GNSConfig.batch_edges_per_frame = 65,536: a batch shares 16 edge slots per
# point instead of each frame keeping 24) against none, in the training stream (GNS dtype TRAIN_EDGE_DTYPE, autotune
# TRAIN_BUDGET_AUTOTUNE, default gemm), then the GNS alone at the stream's padding (24 slots per point) with and
# without a budget that fits the benchmark's frames (36,352).
if has train_budget; then
  BUDGET_OVR=(--override data.color_update=kernel --override model.gns.dtype=${TRAIN_EDGE_DTYPE:-bfloat16})
  VHR_JAX_GPU_AUTOTUNE=${TRAIN_BUDGET_AUTOTUNE:-gemm} step train_budget_none ${TRAIN_LIMIT:-170} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-dressing} --models gnn --envs ${TRAIN_ENVS:-256} --repeats 2 "${BUDGET_OVR[@]}" --override model.gns.batch_edges_per_frame=none
  VHR_JAX_GPU_AUTOTUNE=${TRAIN_BUDGET_AUTOTUNE:-gemm} step train_budget_paper ${TRAIN_LIMIT:-170} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-dressing} --models gnn --envs ${TRAIN_ENVS:-256} --repeats 2 "${BUDGET_OVR[@]}"
fi
# The paper preset's per-task GNS edge slots (config.PAPER_GNS_EDGES) against the old ones sized for dressing (24 a
# point, 65,536 shared by a batch), one process each per task in TRAIN_TASKS; SLOTS_OLD: the tasks that get the old row too.
if has train_slots; then
  for task in ${TRAIN_TASKS:-bathing primitive_shapes}; do
    step "slots_new_$task" ${TRAIN_LIMIT:-110} $PY experiments/bench_train.py --tasks $task --models gnn --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=kernel ${TRAIN_ARGS:-}
    [[ " ${SLOTS_OLD-${TRAIN_TASKS:-bathing primitive_shapes}} " == *" $task "* ]] && step "slots_old_$task" ${TRAIN_LIMIT:-110} $PY experiments/bench_train.py --tasks $task --models gnn --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=kernel --override model.gns.edge_capacity=none --override model.gns.batch_edges_per_frame=65536 ${TRAIN_ARGS:-}
  done
fi
# The training stream's Adam over the parameter tree (the default) against Adam over the raveled parameters
# (train.flat_optimizer: the same updates; the CPU-compiled bathing training step holds 1,021 fusions instead of
# 2,221), one process each per task in TRAIN_TASKS (default bathing) and model in TRAIN_MODELS (default gnn).
if has train_optimizer; then
  for task in ${TRAIN_TASKS:-bathing}; do
    for model in ${TRAIN_MODELS:-gnn}; do
      for flat in false true; do
        step "optimizer_${flat}_${task}_$model" ${TRAIN_LIMIT:-100} $PY experiments/bench_train.py --tasks $task --models $model --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=kernel --override train.flat_optimizer=$flat ${TRAIN_ARGS:-}
      done
    done
  done
fi
# The stream's training (bench_train's train_only rows) with this package and with an older one (BASE, a folder holding
# an exported vhr_jax/, e.g. `git archive b845000 vhr_jax | tar -x -C .peers/train_prev`, carried), one process each,
# per task in TRAIN_TASKS (default dressing bathing) and model in TRAIN_MODELS (default gnn); TRAIN_ARGS as above.
if has train_base; then
  for task in ${TRAIN_TASKS:-dressing bathing}; do
    for model in ${TRAIN_MODELS:-gnn}; do
      step "train_now_${task}_$model" ${TRAIN_LIMIT:-150} $PY experiments/bench_train.py --tasks $task --models $model --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=kernel ${TRAIN_ARGS:-}
      if [ -n "${BASE:-}" ] && [ -d "$BASE/vhr_jax" ]; then
        PYTHONPATH="$BASE:${PYTHONPATH:-}" step "train_base_${task}_$model" ${TRAIN_LIMIT:-150} $PY experiments/bench_train.py --tasks $task --models $model --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=kernel ${TRAIN_ARGS:-}
      else
        echo "== train_base skipped: BASE=${BASE:-} holds no vhr_jax/" | tee -a "$OUT/suite.txt"
      fi
    done
  done
fi
# The stream's training step profiled (command buffers off): op time per named scope (sample, noise, radius
# graph, encode / process / decode, optimizer), per phase and op kind, and the top ops; TRAIN_TASKS, TRAIN_MODELS
# and TRAIN_ARGS as train_optimizer (e.g. TRAIN_ARGS="--override train.flat_optimizer=true").
if has train_profile; then
  for task in ${TRAIN_TASKS:-dressing}; do
    for model in ${TRAIN_MODELS:-gnn}; do
      XLA_FLAGS=$NOCB step "train_profile_${task}_$model" ${TRAIN_LIMIT:-150} $PY experiments/bench_train.py --tasks $task --models $model --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=kernel --profile-train ${TRAIN_ARGS:-}
    done
  done
fi
# XLA's command buffers (CUDA graphs) also around while loops and conditionals (XLA's default leaves them out: FUSION,
# CUBLAS, CUBLASLT, CUSTOM_CALL, CUDNN, DYNAMIC_SLICE_FUSION), so a scan of substeps or of optimiser steps can run as
# one graph: dressing generation (--models none) and the bathing GNS stream, default and +WHILE,+CONDITIONAL.
if has cmdbuf; then
  for flags in "" "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"; do
    tag=default; [ -n "$flags" ] && tag=while
    XLA_FLAGS="$flags" step "cmdbuf_${tag}_gen_dressing" ${CMDBUF_LIMIT:-100} $PY experiments/bench_train.py --tasks dressing --models none --envs 256 --repeats 2 --override data.color_update=kernel
    XLA_FLAGS="$flags" step "cmdbuf_${tag}_bathing_gnn" ${CMDBUF_LIMIT:-100} $PY experiments/bench_train.py --tasks bathing --models gnn --envs 256 --repeats 2 --override data.color_update=kernel
  done
fi
# The paper preset's per-task observation capacity (config.PAPER_CAPACITY) against dressing's 4,096 points for every
# task, one process each per task in TRAIN_TASKS and model in TRAIN_MODELS (default gnn).
if has train_capacity; then
  for task in ${TRAIN_TASKS:-bathing primitive_shapes}; do
    for model in ${TRAIN_MODELS:-gnn}; do
      step "capacity_new_${task}_$model" ${TRAIN_LIMIT:-100} $PY experiments/bench_train.py --tasks $task --models $model --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=kernel ${TRAIN_ARGS:-}
      step "capacity_old_${task}_$model" ${TRAIN_LIMIT:-100} $PY experiments/bench_train.py --tasks $task --models $model --envs ${TRAIN_ENVS:-256} --repeats 2 --override data.color_update=kernel --override data.capacity=4096 ${TRAIN_ARGS:-}
    done
  done
fi
has gns_budget && VHR_JAX_GPU_AUTOTUNE=1 step gns_budget ${GNS_EDGE_LIMIT:-200} $PY experiments/bench_models.py --models gns --sizes dressing --batches 8 --modes infer,train --gns-dtype ${GNS_EDGE_DTYPES:-bfloat16,float32} --gns-edges-per-point 24 --gns-batch-edges 0,36352
# The same rows with each program's top ops (command buffers off), to see where the kernel's time goes.
has gns_edge_profile && XLA_FLAGS=$NOCB VHR_JAX_GPU_AUTOTUNE=${GNS_EDGE_AUTOTUNE:-1} step gns_edge_profile ${GNS_EDGE_LIMIT:-200} $PY experiments/bench_models.py --models gns --sizes ${GNS_EDGE_SIZES:-dressing} --batches ${GNS_EDGE_BATCHES:-8} --modes ${GNS_EDGE_MODES:-infer_model} --gns-dtype ${GNS_EDGE_DTYPES:-float32} --gns-edge-block xla,kernel --gns-edge-rows ${GNS_EDGE_ROWS:-64} --gns-edge-warps ${GNS_EDGE_WARPS:-4} --gns-edge-backward ${GNS_EDGE_BACKWARD:-xla} --gns-edges-per-point ${GNS_EDGE_EPP:-0} --gns-edge-programs ${GNS_EDGE_PROGRAMS:-0} --profile
# The GNS training step beside the peer's, with the graph built inside the step (train) and prebuilt as the peer's
# (train_model), every size at batch 8 (GNS_TRAIN_DTYPES, default bfloat16).
# GNS_TRAIN_SORTED: the sorted-receiver sums on (1), off (0) or both (1,0), each a row set; GNS_TRAIN_CANDIDATES:
# GNSConfig.cell_candidates values (0: none).
has gns_train && step gns_train ${GNS_TRAIN_LIMIT:-200} $PY experiments/bench_models.py --models gns --sizes ${GNS_TRAIN_SIZES:-dressing,bathing,primitive} --batches 8 --modes ${GNS_TRAIN_MODES:-train,train_model} --gns-dtype ${GNS_TRAIN_DTYPES:-bfloat16} --gns-sorted-receivers ${GNS_TRAIN_SORTED:-1} --gns-cell-candidates ${GNS_TRAIN_CANDIDATES:-0} --peer .peers/torch_models --peer-python $PY --peer-batches 8 --peer-args "--tf32 on --modes train"
# Adam per parameter leaf against Adam over the raveled parameters (optax.flatten: the same updates in a few kernels
# instead of ~2 per leaf, 202 leaves) and on parameters kept raveled between steps (flat_params, no per-leaf update
# at all), beside the peer (its Adam is PyTorch's multi-tensor one), one process.
has gns_optimizer && step gns_optimizer ${GNS_OPT_LIMIT:-170} $PY experiments/bench_models.py --models gns --sizes ${GNS_OPT_SIZES:-dressing,bathing} --batches 8 --modes ${GNS_OPT_MODES:-train_model} --gns-dtype ${GNS_TRAIN_DTYPES:-bfloat16} --optimizers ${GNS_OPTIMIZERS:-adam,flat_adam,flat_params} --peer .peers/torch_models --peer-python $PY --peer-batches 8 --peer-args "--tf32 on --modes train"
# The same rows (no peer) with an older package (BASE, as gen_base: a folder holding an exported vhr_jax/), the
# baseline of the same call; GNS_TRAIN_BASES="dir ..." runs one step per folder (gns_train_base_<folder name>).
if has gns_train_base; then
  for base in ${GNS_TRAIN_BASES:-${BASE:-none}}; do
    name=gns_train_base; [ -n "${GNS_TRAIN_BASES:-}" ] && name=gns_train_base_$(basename "$base")
    if [ -d "$base/vhr_jax" ]; then
      PYTHONPATH="$base:${PYTHONPATH:-}" step $name ${GNS_TRAIN_BASE_LIMIT:-${GNS_TRAIN_LIMIT:-200}} $PY experiments/bench_models.py --models gns --sizes ${GNS_TRAIN_SIZES:-dressing,bathing,primitive} --batches 8 --modes ${GNS_TRAIN_MODES:-train,train_model} --gns-dtype ${GNS_TRAIN_DTYPES:-bfloat16}
    else
      echo "== $name skipped: $base holds no vhr_jax/" | tee -a "$OUT/suite.txt"
    fi
  done
fi
# The GNS training step on prebuilt graphs (train_model) with each program's top ops and its op time per scope,
# phase and kind (command buffers off), GNS_TRAIN_DTYPES as gns_train.
has gns_train_profile && XLA_FLAGS=$NOCB step gns_train_profile ${GNS_PROFILE_LIMIT:-120} $PY experiments/bench_models.py --models gns --sizes ${GNS_TRAIN_SIZES:-dressing} --batches 8 --modes train_model --gns-dtype ${GNS_TRAIN_DTYPES:-bfloat16} --profile
has gns_b256 && step gns_b256 120 $PY experiments/bench_models.py --models gns --sizes dressing --batches 256 --modes infer_model --gns-dtype float32,bfloat16
# Dressing generation alone (``--models none``) with each colour update of the sweep, one process each.
# A row on a fresh H100 took 53-55 s to initialise its carry (2026-12-24): 85 s cut every row before timing; on a
# fresh H200 49 s, then 28-36 s compiling: 100 s cut one (hence 150).
if has gen_updates; then
  for update in ${GEN_UPDATES:-scatter coalesced kernel}; do
    step "gen_$update" ${GEN_LIMIT:-150} $PY experiments/bench_train.py --tasks ${GEN_TASKS:-dressing} --models none --envs ${GEN_ENVS:-256} --repeats 2 --override data.color_update=$update
  done
fi
# The cuda row with its tethers, contacts and substep end as one CUDA kernel and the labels as one CUDA block a
# frame, named (both are on by default: gen_updates with GEN_UPDATES=cuda runs the same), and without either
# (the XLA forms: SolverConfig.cuda_contacts=False, LabelConfig.kernel="xla").
has gen_cuda_all && step gen_cuda_all ${GEN_LIMIT:-150} $PY experiments/bench_train.py --tasks ${GEN_TASKS:-dressing} --models none --envs ${GEN_ENVS:-256} --repeats 2 --override data.color_update=cuda --override data.cuda_contacts=true --override data.label_kernel=cuda
# The substep end built with at most 64 registers a thread (cuda_sweep.cu, through VHR_JAX_NVCC_FLAGS, its own
# library): four blocks to an SM, 48 bytes spilled.
has gen_b4 && VHR_JAX_NVCC_FLAGS="-DVHR_CONTACT_MIN_BLOCKS=4" step gen_b4 ${GEN_LIMIT:-150} $PY experiments/bench_train.py --tasks ${GEN_TASKS:-dressing} --models none --envs ${GEN_ENVS:-256} --repeats 2 --override data.color_update=cuda
has gen_xla_contacts && step gen_xla_contacts ${GEN_LIMIT:-150} $PY experiments/bench_train.py --tasks ${GEN_TASKS:-dressing} --models none --envs ${GEN_ENVS:-256} --repeats 2 --override data.color_update=cuda --override data.cuda_contacts=false --override data.label_kernel=xla
# The kernel row with the sweep's old particle layout, three scattered words (SolverConfig.kernel_layout; the
# default, vec4, made the sweep 1.48x faster on an H100).
has gen_components && step gen_components ${GEN_LIMIT:-150} $PY experiments/bench_train.py --tasks ${GEN_TASKS:-dressing} --models none --envs ${GEN_ENVS:-256} --repeats 2 --override data.color_update=kernel --override data.kernel_layout=components
# The kernel row with an older package (BASE: a folder holding an exported vhr_jax/, e.g.
# `git archive 928b900 vhr_jax | tar -x -C .peers/base`, carried), the baseline of the same call (GEN_BASE_ARGS:
# more arguments, e.g. "--override data.cuda_contacts=true").
if has gen_base; then
  if [ -n "${BASE:-}" ] && [ -d "$BASE/vhr_jax" ]; then
    PYTHONPATH="$BASE:${PYTHONPATH:-}" step gen_base ${GEN_LIMIT:-150} $PY experiments/bench_train.py --tasks ${GEN_TASKS:-dressing} --models none --envs ${GEN_ENVS:-256} --repeats 2 --override data.color_update=${GEN_UPDATE:-kernel} ${GEN_BASE_ARGS:-}
  else
    echo "== gen_base skipped: BASE=${BASE:-} holds no vhr_jax/" | tee -a "$OUT/suite.txt"
  fi
fi
# The compiled generation program's HLO (no scene simulated), and what each of its kernels writes (hlo_fusions.py).
if has hlo; then
  step hlo ${HLO_LIMIT:-120} $PY experiments/bench_train.py --tasks ${GEN_TASKS:-dressing} --models none --envs ${GEN_ENVS:-256} --override data.color_update=kernel --dump-hlo "$OUT/hlo"
  for f in "$OUT"/hlo/*.hlo.txt.gz; do [ -f "$f" ] && $PY experiments/hlo_fusions.py "$f" --top 40 > "${f%.hlo.txt.gz}.kernels.jsonl" 2> "${f%.hlo.txt.gz}.kernels.txt"; done
fi
# The same for the GNS training step on prebuilt graphs (bfloat16, B = 8): its programs' kernels per scope.
if has hlo_gns; then
  step hlo_gns ${HLO_GNS_LIMIT:-150} $PY experiments/bench_models.py --models gns --sizes ${GNS_TRAIN_SIZES:-primitive,dressing} --batches 8 --modes train_model --gns-dtype ${GNS_TRAIN_DTYPES:-bfloat16} --iters 3 --train-iters 3 --dump-hlo "$OUT/hlo_gns"
  for f in "$OUT"/hlo_gns/*.hlo.txt.gz; do [ -f "$f" ] && $PY experiments/hlo_fusions.py "$f" --top 40 --scopes encode,process,decode,radius_graph,compact_batch_edges > "${f%.hlo.txt.gz}.kernels.jsonl" 2> "${f%.hlo.txt.gz}.kernels.txt"; done
fi
# Where a generation step's time goes (op time per named scope: solver parts, neighbour list,
# observation), then its cost at half the substeps and at twice the scenes, all with the kernel sweep
# (GEN_PROFILE_ARGS: more arguments, e.g. "--override data.cuda_contacts=true").
has gen_profile && XLA_FLAGS=$NOCB step gen_profile ${GEN_PROFILE_LIMIT:-130} $PY experiments/bench_train.py --tasks ${GEN_TASKS:-dressing} --models none --envs ${GEN_ENVS:-256} --repeats 1 --override data.color_update=${GEN_UPDATE:-kernel} ${GEN_PROFILE_ARGS:-} --profile
# The self-collision neighbour list on real full-size gown states: occupancy, and its time reading all
# 27 C slots against the task's candidate_capacity and smaller ones, each with both selections (same lists checked bit for bit).
has neighbors && step neighbors ${NEIGHBORS_LIMIT:-150} $PY experiments/bench_neighbors.py --trajectories ${NEIGHBORS_SCENES:-8} --frames ${NEIGHBORS_FRAMES:-0} --stride 4 --candidates ${NEIGHBORS_L:-none,task,320,256} --selections ${NEIGHBORS_SELECTIONS:-compact,sort}
# The old observation path (whole raster windows, every pixel voxel filtered) beside the default packed one.
has gen_windows && step gen_windows ${GEN_LIMIT:-150} $PY experiments/bench_train.py --tasks ${GEN_TASKS:-dressing} --models none --envs ${GEN_ENVS:-256} --repeats 2 --override data.color_update=kernel --override data.raster_pair_capacity=none --override data.cloth_pixel_capacity=none
# The sweep kernel's chunk rows / warps on a gown-sized sheet (68 x 68, 256 scenes), one process each.
if has kernel_chunks; then
  for rw in ${KERNEL_CHUNKS:-1024:4 1024:8 512:4 512:2 256:2 256:1 2048:8 2048:16}; do
    XLA_FLAGS=$NOCB step "kernel_${rw%:*}_${rw#*:}" 60 $PY experiments/bench_sim.py --sizes 68 --batches 256 --methods gauss_seidel --color-update kernel --kernel-rows ${rw%:*} --kernel-warps ${rw#*:} --frames 2 --max-particles 0 --profile
  done
fi
# The sweep as a shared-memory CUDA kernel behind jax.ffi (vhr_jax/sim/cuda_sweep, compiled here with nvcc) against
# the Pallas kernel and the XLA sweep: the gown and a 68 x 68 sheet, CUDA_SWEEP_SCENES scenes, threads per scene.
has cuda_sweep && step cuda_sweep ${CUDA_SWEEP_LIMIT:-240} $PY experiments/bench_cuda_sweep.py --cloths ${CUDA_SWEEP_CLOTHS:-gown,68} --scenes ${CUDA_SWEEP_SCENES:-64,256} --threads ${CUDA_SWEEP_THREADS:-256,512,1024}
# Issue 2's benchmark rows (particle-substeps/s and the bandwidth floor's fraction) with the Pallas and the CUDA sweep.
# The CUDA sweep with its self-collision pass in the same kernel, beside the Pallas sweep + Pallas pair kernel and
# the CUDA sweep + Pallas pair kernel, on squashed gowns with a few thousand pairs each.
has cuda_pairs && step cuda_pairs ${CUDA_PAIRS_LIMIT:-150} $PY experiments/bench_cuda_sweep.py --cloths gown --scenes ${CUDA_PAIRS_SCENES:-256} --threads 512 --x0 shared --pairs
has sim_cuda && step sim_cuda ${SIM_CUDA_LIMIT:-240} $PY experiments/bench_sim.py --sizes ${SIM_CUDA_SIZES:-25,50,100} --batches ${SIM_CUDA_BATCHES:-64,256,1024} --methods gauss_seidel --color-update kernel,cuda --frames 2 --max-particles 0
# The sweep kernel's particle layouts (one 16-byte row of x0 and one of dx, or three 4-byte
# words of each) on the same sheet, alternated, one process.
has kernel_layout && step kernel_layout ${KERNEL_LAYOUT_LIMIT:-100} $PY experiments/bench_sim.py --sizes ${KERNEL_LAYOUT_SIZES:-68} --batches ${KERNEL_LAYOUT_BATCHES:-256} --methods gauss_seidel --color-update kernel --kernel-layout ${KERNEL_LAYOUTS:-vec4,components,vec4,components} --frames 2 --max-particles 0
# The GNS batched at 32 (and 16) in bfloat16 and float32, autotuner on: per-frame inference.
has gns_b32 && VHR_JAX_GPU_AUTOTUNE=1 step gns_b32 ${GNS_B32_LIMIT:-150} $PY experiments/bench_models.py --models gns --gns-dtype bfloat16,float32 --sizes dressing --batches 32,16 --modes infer_model,infer
has gen_substeps && step gen_substeps ${GEN_LIMIT:-150} $PY experiments/bench_train.py --tasks ${GEN_TASKS:-dressing} --models none --envs ${GEN_ENVS:-256} --repeats 1 --override data.color_update=kernel --override data.substeps=${GEN_SUBSTEPS:-20}
has gen_envs && step gen_envs ${GEN_ENVS_LIMIT:-110} $PY experiments/bench_train.py --tasks ${GEN_TASKS:-dressing} --models none --envs ${GEN_MORE_ENVS:-512} --repeats 1 --override data.color_update=kernel
# How much of a task's labels a k-NN median on a few geometric features explains, on full-size sets.
has learnability && step learnability_${LEARN_TASK:-dressing} ${LEARN_LIMIT:-240} $PY experiments/label_learnability.py --task ${LEARN_TASK:-dressing} --preset paper --fit-trajectories ${LEARN_FIT:-16} --eval-dir runs/eval_sets_learn data.val_trajectories=${EVAL_TRAJ:-10} data.eval_frame_stride=5
has train && step train ${TRAIN_LIMIT:-200} $PY experiments/bench_train.py --tasks ${TRAIN_TASKS:-dressing,bathing} --models ${TRAIN_MODELS:-gnn} --envs ${TRAIN_ENVS:-256} --repeats 2
# One force model (TASK_MODEL: gnn, pointnet2, mlp; TASK_ARGS: more overrides) per task at the paper's sizes, trained for TASK_STEPS steps (evaluation sets cut
# to EVAL_TRAJ trajectories, every 5th frame) into runs/TASK-MODEL-force; the run directories stay outside $OUT (the
# checkpoints hold the replay buffer), their config, metrics and tables come back.
if has task_models; then
  for task in ${MODEL_TASKS:-dressing bathing dish_washing primitive_shapes}; do
    step "model_$task" ${TASK_LIMIT:-140} $PY -m vhr_jax.train --task "$task" --model ${TASK_MODEL:-gnn} --target force --preset paper \
      --steps ${TASK_STEPS:-2000} --out "runs/$task-${TASK_MODEL:-gnn}-force" data.val_trajectories=${EVAL_TRAJ:-10} \
      data.test_trajectories=${EVAL_TRAJ:-10} data.eval_frame_stride=5 data.buffer_frames=16384 \
      data.min_buffer_frames=2048 train.checkpoint_every=${TASK_STEPS:-2000} train.learning_rate=${TASK_LR:-1e-3} \
      train.progress=false data.eval_dir=runs/eval_sets ${TASK_ARGS:-}
    run="$task-${TASK_MODEL:-gnn}-force"
    mkdir -p "$OUT/runs/$run"
    cp runs/$run/{config.json,metrics.jsonl,eval.json,eval.md} "$OUT/runs/$run/" 2>/dev/null
  done
fi
# Per task a force run and a contact run of one model family (PAIR_MODEL) on the same cached sets, then
# `python -m vhr_jax.evaluate` of the two: the paper's table with contact F1 and the combined estimate.
# FORCE_ARGS go to the force run only (e.g. the gripper offset and the Huber loss); TASK_ARGS to both.
if has task_pairs; then
  for task in ${MODEL_TASKS:-dressing bathing dish_washing primitive_shapes}; do
    for target in force contact; do
      if [ $target = force ]; then steps=${FORCE_STEPS:-2000} extra=${FORCE_ARGS:-}; else steps=${CONTACT_STEPS:-1000} extra=; fi
      run="$task-${PAIR_MODEL:-pointnet2}-$target"
      step "pair_$run" ${PAIR_LIMIT:-300} $PY -m vhr_jax.train --task "$task" --model ${PAIR_MODEL:-pointnet2} --target $target \
        --preset paper --steps $steps --out "runs/$run" data.val_trajectories=${EVAL_TRAJ:-10} \
        data.test_trajectories=${EVAL_TRAJ:-10} data.eval_frame_stride=5 data.buffer_frames=16384 \
        data.min_buffer_frames=2048 train.checkpoint_every=$steps train.learning_rate=${TASK_LR:-1e-3} \
        train.progress=false data.eval_dir=runs/eval_sets ${TASK_ARGS:-} $extra
      mkdir -p "$OUT/runs/$run"
      cp runs/$run/{config.json,metrics.jsonl,eval.json,eval.md} "$OUT/runs/$run/" 2>/dev/null
    done
    step "pair_eval_$task" ${PAIR_EVAL_LIMIT:-120} $PY -m vhr_jax.evaluate "runs/$task-${PAIR_MODEL:-pointnet2}-force" \
      "runs/$task-${PAIR_MODEL:-pointnet2}-contact" --out "$OUT/runs/$task-${PAIR_MODEL:-pointnet2}-table"
  done
fi
# The device returns at most 8 files: pack every step's output into one archive beside the summary.
tmp=$(mktemp -d) && tar czf "$tmp/suite.tgz" -C "$OUT" --exclude ./suite.txt --exclude ./gpu.txt . \
  && find "$OUT" -mindepth 1 ! -name suite.txt ! -name gpu.txt -delete && mv "$tmp/suite.tgz" "$OUT/"
exit 0
