#!/usr/bin/env bash
# GPU benchmarks on a lent device machine (see BENCHMARKS.md). The device image has jax+CUDA, flax and optax;
# mujoco / mujoco-mjx come as cp312 wheels carried in .whl/ (scripts/fetch_device_wheels.sh). Results land in $OUT.
#   JOBS="train train_flags settle conv al compile scale alrun reproduce ik grad" BATCHES=1024,8192,32768 bash scripts/device_bench.sh
# compile: the traced round's compile time vs its parts' (scripts/bench_compile.py).
# switch: host rounds beside a tracing thread at two interpreter switch intervals (scripts/bench_switch.py);
# evalc: the evaluation's first calls, eager / unpadded against compiled chunks / padded (scripts/bench_eval_compiles.py).
# AL_WARM (al): on,off runs bench_al with the robot's warm starts on and off (MJX: host rounds); warm: bench_warm.py.
# AL_RACE (al): on,off runs it with settles from starts raced against the reference pose and without (MjxOptions.race_starts).
# AL_AHEAD (al): on,off runs it with round 1's programs compiled while D_0 and model 0 run, and in round 1.
# train_flags: bench_train under TRAIN_XLA_FLAGS (default: CUDA-graph command buffers incl. while loops).
# alrun: the paper preset's active learning into runs/reproduce_paper/active for AL_MINUTES of rounds;
# reproduce: resumes it (REPRO_ARGS="--max-minutes M" bounds the rounds), then evaluates; REPRO_FRESH=1 starts it
# from an empty folder (XLA's cache in .jaxcache is kept: a second call on a warm machine compiles nothing);
# repro2: from an empty folder twice in one call (REPRO2_FIRST_S / REPRO2_SECOND_S: each one's limit), cold then cached; REPRO_ARGS as for reproduce
#   (e.g. REPRO_ARGS="--warm-starts learned").
# ablate: the final model trained on other data or in other ways (scripts/ablate_final_model.py) on that folder;
#   by default the final model (all+ynormD0) with gamma 0.8 and wider + longer, 3 seeds each (ABLATE_VARIANTS, ABLATE_SEEDS).
# JAC_CHUNK (settle): comma list of MjxSettler.jac_chunk (0: its default); profile: scripts/profile_settle.py at PROFILE_BATCH.
# RES_CHUNK (settle): comma list of MjxSettler.res_chunk (0: its default; at least the batch: every residual each iteration).
# HALVINGS (settle): comma list of MjxSettler.max_halvings (default: its own; none: never stop a sample early).
# TAIL (settle): comma list of default/on/off, MjxSettler.tail_chunks (a tail of stragglers in one small chunk).
# TRAIN_EPOCHS (train, train_flags): epochs timed (default the paper's 500); TRAIN_UNROLL, TRAIN_ALIGN, TRAIN_FLAT, TRAIN_SEEDS:
#   comma lists of TrainConfig.unroll / row_align ("auto": its default on the device), flat_optimizer (0/1) and seeds.
# TRAIN_SETS (train): comma list of dataset sizes timed alone, vmapped over one, and in one vmapped run (bench_train --sets).
# csettle: the C MuJoCo settle on the machine's cores, both Jacobians (CS_JACOBIAN) at CS_THREADS threads.
# direction: the Newton direction of one chunk of stiffnesses timed alone (scripts/bench_direction.py) at DIRECTION_ROWS.
# STIFFNESS (settle): comma list of assembled (default), closed_form and mjx, the Jacobians MjxSettler takes.
# FACTOR (settle): comma list of default, lu and inverse: what MjxSettler keeps of a stiffness (MjxOptions.factor).
# CONTACT (settle): on,off (default): the committed asset (strut contact) and the contact-free model, one run.
# STEP_RESIDUAL (settle): mjx,closed_form (default): steps on MJX's residual, or on the closed form with MJX's deciding at the end.
# STARTS (settle): reference (default),model: from the reference pose and/or from learned starts fitted on FIT_SAMPLES
#   cold settles (tensegrax.sim.starts); SETTLE_MODE: chord (default) or newton (MjxOptions.jacobian_mode).
# VARIANTS (settle): settlers as MjxOptions fields, e.g. "factor=cholesky,check_at=step;jac_chunk=2048" (bench_settle
#   --variants: replaces the grid above, the same inputs for each); TRACE=1: each variant's kernels, traced once more.
#   The fastest settler measured (BENCHMARKS.md, first section; one H200, 73,942 converged eq/s at BATCHES=65536), with
#   SETTLE_MODE=newton STARTS=model RELIN=1.0: "factor=direction,compact=32,check_at=step,step_residual=closed_form,
#   restart=30,jac_chunk=2048,res_chunk=8192,shifts=1e-5/1e-3/1e-1,halve_ahead=4".
# Measured on one H100 (2026-12-15): train ~35 s; settle BATCHES=8192,32768 RELIN=0.5,0.375 POOLS=0,8192
# made 4 MJX rows (first calls 41-70 s, ~35 s of it compile) before its 420 s limit;
# conv ~40 s; al (paper preset) spends ~100 s on D0 + model 0, and its traced round's first compile
# did not finish in the ~190 s left of a 300 s limit: give al a call of its own (AL_MODE=host times
# the host round, whose settle is the already-compiled collect function).
# scratch files of this call in a folder of its own (another job or user on the machine keeps its /tmp names)
TMPD=$(mktemp -d) || exit 1
trap 'rm -rf "$TMPD"' EXIT
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$TMPD/site" .whl/*.whl \
  && export PYTHONPATH=$TMPD/site:$PWD || exit 1
export PYTHONUNBUFFERED=1 OUT=${OUT:-runs}
# XLA's persistent cache in an ignored folder: a later call on the still-warm machine skips the compiles
# (CACHE_MIN_S: programs compiling faster are not stored; the command line's own default is 1 s, tensegrax/jaxcache.py)
export JAX_COMPILATION_CACHE_DIR=$PWD/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${CACHE_MIN_S:-2}
mkdir -p "$OUT"
# Posture renders (Fig. 6) need EGL: the image has none, so the GL loaders may travel as .debs in .gl/
# (see .library/device/README). MUJOCO_GL=egl is exported only if a test render works with it; with
# it set and no libEGL, `import mujoco` itself raises.
if ls .gl/*.deb >/dev/null 2>&1; then
  for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig
  v=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
  [ -f $v ] && export __EGL_VENDOR_LIBRARY_FILENAMES=${__EGL_VENDOR_LIBRARY_FILENAMES:-$v}
  if MUJOCO_GL=egl python3 -c "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>'); mujoco.Renderer(m, 8, 8).render()" 2>"$TMPD/egl_check.txt"; then
    export MUJOCO_GL=egl; echo "MUJOCO_GL=egl (test render ok)"
  else tail -n 5 "$TMPD/egl_check.txt"; echo "EGL test render failed: posture figures fall back to wireframes"; fi
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv  # (stdout: $OUT holds at most 8 files)
# XLA's fusion autotuner (native vs Triton emitters, timed on the card at compile time) is off unless
# FUSION_AUTOTUNER=1: with it on, a paper run met XLA's "Very slow compile" alarm on a reduce fusion and
# did not finish its first round in ~9 min. Dropped again if this XLA does not know the flag.
versions() { python3 -c "import jax, mujoco, flax; print('jax', jax.__version__, jax.devices(), 'mujoco', mujoco.__version__, 'flax', flax.__version__)"; }
XLA_BASE=${XLA_FLAGS:-}
if [ "${FUSION_AUTOTUNER:-0}" = 0 ]; then
  export XLA_FLAGS="${XLA_BASE:+$XLA_BASE }--xla_gpu_experimental_enable_fusion_autotuner=false"
  versions && echo "XLA_FLAGS=$XLA_FLAGS" || { export XLA_FLAGS=$XLA_BASE; echo "fusion-autotuner flag refused; left on"; versions; }
else versions; fi
quiet() { grep -v "^W0000\|^I0000\|warp"; }
# The long jobs' progress (tqdm every TQDM_MININTERVAL s, one line each) goes to a log in the packed folder,
# so a call killed at the device's limit still says where it was; `timeout -s ABRT` with
# PYTHONFAULTHANDLER makes a job cut at its own limit print every thread's Python stack first.
export PYTHONFAULTHANDLER=1 TQDM_MININTERVAL=${TQDM_MININTERVAL:-20}
# These jobs run with JAX_LOG_COMPILES=1 (LOG_COMPILES=0 turns it off): each compile and its time; only
# those of a second or more are kept, so the log says which program a slow first round waited on.
logged() { stdbuf -oL tr '\r' '\n' | grep --line-buffered -v "^W0000\|^I0000\|warp\|^ *$" \
           | grep --line-buffered -v -E "^(WARNING:[^ ]*:)?(Compiling |Finished (tracing|jaxpr to MLIR|XLA compilation).* in ([0-9.]+e-[0-9]+|0\.[0-9]+) sec$)" \
           | while IFS= read -r l; do printf '%s %s\n' "$(date +%T)" "$l"; done | tee -a "$REPRO/log_$1.txt"; }
# The paper reproduction lives in an ignored folder, so a later call on the still-warm machine resumes
# it; each call packs what it has into $OUT (at most 8 files come back): logs, reports and figures in
# reproduce_paper.tgz, and what a resume needs in state.json + state.tgz.NN (tensegrax/snapshot.py).
# A fresh machine resumes it from the last call's state pack: copy that call's state.json and
# state.tgz.NN into an ignored .resume/ and name .resume in carry (with .whl and .gl: 64 MiB in all).
# RESUME_PACK=0 leaves the state pack out (it is the D_0 data, the newest checkpoints and eval/).
# A state made elsewhere resumes the same way: e.g. D_0 and model 0 on a CPU with the MJX settle
#   tensegrax active-learn --preset paper --backend mjx --rounds-mode host --max-minutes 0 --out runs/reproduce_paper/active
#   tensegrax snapshot pack runs/reproduce_paper .resume/state --part-mib 15     (~28 MiB)
# then JOBS=alrun spends the call on rounds; beside that pack carry the wheels (without GL=1) and no .gl.
REPRO=runs/reproduce_paper
if [ -f .resume/state.json ] && [ ! -d $REPRO ]; then python3 -m tensegrax.snapshot unpack .resume/state.json --into runs || exit 1; fi
pack() { [ -d $REPRO ] || return 0
  ( flock 9  # the minute packer and a job's own pack take turns
    tar czf "$TMPD/pack.tgz" --exclude=ckpt --exclude='*.npz' -C runs reproduce_paper && mv -f "$TMPD/pack.tgz" "$OUT/reproduce_paper.tgz"
    [ "${RESUME_PACK:-1}" = 1 ] && rm -f "$TMPD"/state.* && python3 -m tensegrax.snapshot pack $REPRO "$TMPD/state" --part-mib 15 >/dev/null \
      && rm -f "$OUT"/state.json "$OUT"/state.tgz.* && cp "$TMPD"/state.tgz.* "$OUT"/ && cp "$TMPD/state.json" "$OUT"/  # manifest last
  ) 9>"$TMPD/pack.lock"; }
# Also every 60 s while a job that writes the reproduction runs: a command killed at the device's limit still
# returns what it had. Only then: beside a timing job the packer's compression would share its cores (a folder
# left by an earlier call on the warm machine would be packed again and again).
case " ${JOBS:-train settle} " in
  *" reproduce "*|*" repro2 "*|*" alrun "*|*" ablate "*)
    (while sleep 60; do pack; done) & PACKER=$!
    trap 'kill $PACKER 2>/dev/null; rm -rf "$TMPD"' EXIT ;;
esac
for job in ${JOBS:-train settle}; do
  case $job in
    train) timeout ${TRAIN_TIMEOUT:-150} python3 scripts/bench_train.py --epochs "${TRAIN_EPOCHS:-500}" --unroll "${TRAIN_UNROLL:-auto}" --row-align "${TRAIN_ALIGN:-auto}" --flat "${TRAIN_FLAT:-0}" --seeds "${TRAIN_SEEDS:-1}" --sets "${TRAIN_SETS:-}" --out "$OUT/bench_train_gpu.json" 2>&1 | tail -n 12 ;;
    train_flags) XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }${TRAIN_XLA_FLAGS:---xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL}" \
              timeout ${TRAIN_TIMEOUT:-150} python3 scripts/bench_train.py --epochs "${TRAIN_EPOCHS:-500}" --unroll "${TRAIN_UNROLL:-auto}" --row-align "${TRAIN_ALIGN:-auto}" --flat "${TRAIN_FLAT:-0}" --out "$OUT/bench_train_gpu_flags.json" 2>&1 | tail -n 5 ;;
    settle) timeout ${SETTLE_TIMEOUT:-400} python3 scripts/bench_settle.py --batches "${BATCHES:-1024,8192,32768}" \
              --c-samples "${C_SAMPLES:-2000}" --agree 64 --contact "${CONTACT:-on,off}" --relin-frac "${RELIN:-0.375,1.0}" --pools "${POOLS:-0}" --broyden "${BROYDEN:-0}" --jac-chunk "${JAC_CHUNK:-0}" --res-chunk "${RES_CHUNK:-0}" --max-halvings "${HALVINGS:-default}" --tail "${TAIL:-default}" --stiffness "${STIFFNESS:-assembled}" --factor "${FACTOR:-default}" --step-residual "${STEP_RESIDUAL:-mjx,closed_form}" --starts "${STARTS:-reference}" --fit-samples "${FIT_SAMPLES:-8192}" --mode "${SETTLE_MODE:-chord}" \
              --variants "${VARIANTS:-}" ${TRACE:+--trace "$TMPD/trace"} --out "$OUT/bench_settle_gpu.json" 2>&1 | quiet ;;
    direction) timeout ${DIRECTION_TIMEOUT:-120} python3 scripts/bench_direction.py --rows "${DIRECTION_ROWS:-512,2048,8192}" \
              --out "$OUT/bench_direction_gpu.json" 2>&1 | quiet ;;
    csettle) timeout ${CSETTLE_TIMEOUT:-200} python3 scripts/bench_settle_cpu.py --n "${CS_N:-400}" --jacobian "${CS_JACOBIAN:-mujoco,coloured}" \
              --threads "${CS_THREADS:-1,4,16}" --out "$OUT/bench_settle_cpu_host.json" 2>&1 | quiet ;;
    profile) timeout ${PROFILE_TIMEOUT:-300} python3 scripts/profile_settle.py --batch "${PROFILE_BATCH:-8192}" --pool "${PROFILE_POOL:-0}" \
              ${PROFILE_CHUNK:+--jac-chunk $PROFILE_CHUNK} --out "$OUT/profile_settle_gpu.json" 2>&1 | quiet ;;
    conv) timeout ${CONV_TIMEOUT:-200} python3 scripts/check_convergence.py --n "${CONV_N:-4096}" --pool "${CONV_POOL:-0}" --relin-frac "${CONV_RELIN:-0.375}" ${CONV_BROYDEN:+--broyden} \
              --out "$OUT/convergence_gpu.json" 2>&1 | quiet ;;
    al) timeout ${AL_TIMEOUT:-500} python3 scripts/bench_al.py --preset paper --rounds "${AL_ROUNDS:-6}" --backend mjx --rounds-mode "${AL_MODE:-auto}" \
              --warm-start "${AL_WARM:-default}" --precompile "${AL_AHEAD:-default}" --race "${AL_RACE:-default}" --out "$OUT/bench_al_gpu.json" 2>&1 | quiet | tail -n 20 ;;
    # warm: MJX and C MuJoCo (the machine's threads) from the reference pose and from kept equilibria, on the
    # inputs of an active-learning run (after reproduce or alrun: its final.npz)
    warm) timeout ${WARM_TIMEOUT:-300} python3 scripts/bench_warm.py --run "${WARM_RUN:-$REPRO/active}" --backend mujoco,mjx \
              --test "${WARM_TEST:-2048}" --out "$OUT/bench_warm_gpu.json" 2>&1 | quiet | tail -n 24 ;;
    # ik / grad: refined IK of 100 targets x 8 postures and the derivatives' timings; IK_MODEL: a run folder
    # with eval/active_model, active/run.json and active/final.npz (e.g. the H200 state pack's, carried in .ikmodel)
    ik) timeout ${IK_TIMEOUT:-400} python3 scripts/bench_ik.py --model "${IK_MODEL:-.ikmodel/paper}" --backend mjx --warmup 100 \
              --out "$OUT/bench_ik_gpu.json" 2>&1 | quiet | tail -n 6 ;;
    grad) timeout ${GRAD_TIMEOUT:-200} python3 scripts/bench_grad.py --batch "${GRAD_BATCH:-1024}" --backend mujoco,mjx \
              --out "$OUT/bench_grad_gpu.json" 2>&1 | quiet | tail -n 6 ;;
    compile) timeout ${COMPILE_TIMEOUT:-400} python3 scripts/bench_compile.py --out "$OUT/bench_compile_gpu.json" 2>&1 | quiet ;;
    switch) timeout ${SWITCH_TIMEOUT:-200} python3 scripts/bench_switch.py --rounds "${SWITCH_ROUNDS:-60}" --out "$OUT/bench_switch_gpu.json" 2>&1 | quiet | tail -n 6 ;;
    evalc) timeout ${EVALC_TIMEOUT:-200} python3 scripts/bench_eval_compiles.py --out "$OUT/bench_eval_compiles_gpu.json" 2>&1 | quiet | tail -n 8 ;;
    scale) timeout ${SCALE_TIMEOUT:-500} python3 scripts/bench_scale.py --per-device "${PER_DEVICE:-32768}" \
              --out "$OUT/bench_scale_gpu.json" 2>&1 | quiet ;;
    alrun) mkdir -p $REPRO; JAX_LOG_COMPILES=${LOG_COMPILES:-1} timeout -s ABRT ${ALRUN_TIMEOUT:-550} python3 -m tensegrax.cli active-learn --preset paper --backend mjx \
              --rounds-mode "${AL_MODE:-host}" --max-minutes "${AL_MINUTES:-6}" --out $REPRO/active 2>&1 | logged alrun | tail -n 20
           pack ;;
    ablate) timeout -s ABRT ${ABLATE_TIMEOUT:-540} python3 scripts/ablate_final_model.py --run $REPRO --backend mjx \
              --variants "${ABLATE_VARIANTS:-all+ynormD0+g0.8,all+ynormD0+wide+long}" --seeds ${ABLATE_SEEDS:-3} \
              --out "$OUT/ablate_final_model.json" 2>&1 | logged ablate | tail -n 12 ;;
    reproduce) [ "${REPRO_FRESH:-0}" = 1 ] && rm -rf $REPRO; mkdir -p $REPRO; JAX_LOG_COMPILES=${LOG_COMPILES:-1} timeout -s ABRT ${REPRO_TIMEOUT:-550} python3 -m tensegrax.cli reproduce --preset paper --backend mjx \
              --rounds-mode "${AL_MODE:-host}" ${REPRO_ARGS:-} --out $REPRO 2>&1 | logged reproduce | tail -n 40
           pack ;;
    # repro2: the reproduction from an empty folder twice in one call, the first with the caches as they are (on a
    # fresh machine: empty), the second with what the first left; the first's pack kept as reproduce_first.tgz
    repro2) for k in first second; do rm -rf $REPRO; mkdir -p $REPRO
              JAX_LOG_COMPILES=${LOG_COMPILES:-1} timeout -s ABRT $([ $k = first ] && echo ${REPRO2_FIRST_S:-330} || echo ${REPRO2_SECOND_S:-240}) \
                python3 -m tensegrax.cli reproduce --preset paper --backend mjx --rounds-mode "${AL_MODE:-host}" ${REPRO_ARGS:-} --out $REPRO 2>&1 \
                | logged "reproduce_$k" | tail -n 12
              RESUME_PACK=0 pack; [ $k = first ] && mv -f "$OUT/reproduce_paper.tgz" "$OUT/reproduce_first.tgz"; done ;;
  esac
done
