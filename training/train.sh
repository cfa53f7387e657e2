#!/usr/bin/env bash
# Train (or resume) the embedded default model's stage-1 networks from the committed state.
#
#   training/train.sh vae STEPS            VAE up to STEPS total steps (training/state/vae)
#   training/train.sh flow STEPS [CHUNK]   flow + image encoder up to STEPS total steps
#                                          (training/state/flow), in chunks of CHUNK steps
#                                          (default 500); after each chunk the exported EMA
#                                          model reconstructs the held-out validation scans
#                                          (bench synthetic, visible condition, unguided, seed 0,
#                                          cfg 2, kept so that recon.jsonl stays comparable;
#                                          the shipped model runs cfg 1; RECON_CFG overrides)
#                                          and the mean CD-L1 / F@0.05 go to
#                                          training/state/flow/recon.jsonl
#   training/train.sh ship                 copy the trained model into assets/default-model
#                                          (keeping its tuned sampler and guidance settings)
#
# FLOW_CONFIG / FLOW_STATE pick another flow run (default training/flow.json and
# training/state/flow), e.g. FLOW_CONFIG=training/flow-s4.json FLOW_STATE=training/state/flow-s4.
#
# Everything resumes from the files in training/state alone (weights, Adam moments, EMA, step,
# seed, config), so a session on a fresh machine goes on where the last one stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
# CONTACTGEN_BIN: a copy of the binary to train with (so rebuilding the tree mid-run is safe)
bin=${CONTACTGEN_BIN:-target/release/contactgen}
[ -x "$bin" ] || cargo build --release
kind=${1:?vae, flow or ship}
st=${FLOW_STATE:-training/state/flow}
fcfg=${FLOW_CONFIG:-training/flow.json}
case "$kind" in
vae)
  "$bin" train vae --config training/vae.json --out training/state/vae --resume --steps "${2:?STEPS}"
  ;;
flow)
  total=${2:?STEPS}
  chunk=${3:-500}
  while :; do
    done_steps=0
    [ -f "$st/train_state.json" ] && done_steps=$(grep -o '"step": *[0-9]*' "$st/train_state.json" | head -1 | grep -o '[0-9]*$')
    [ "$done_steps" -ge "$total" ] && break
    next=$(( (done_steps / chunk + 1) * chunk ))
    [ "$next" -gt "$total" ] && next=$total
    "$bin" train flow --config "$fcfg" --out "$st" --resume --steps "$next"
    # at the shipped model's cfg 2 (the state's pipeline.json keeps the released 7.5; since
    # 2026-12-22, step 3500 of the view-frame run: the lines before sampled at 7.5)
    # each run's own scratch folder, so that two runs at once do not read each other's results
    rv="runs/val-recon/$(basename "$st")"
    "$bin" bench synthetic --model "$st" --meshes "$st/val-meshes" --conditions visible \
      --methods none --seed 0 --cfg "${RECON_CFG:-2}" --quiet --out "$rv" > /dev/null
    "$bin" train recon-summary --results "$rv/results.json" --step "$next" >> "$st/recon.jsonl"
    tail -1 "$st/recon.jsonl"
  done
  ;;
ship)
  # the flow run of FLOW_STATE / FLOW_CONFIG, with the VAE its config names ("vae_dir",
  # relative to the config's folder)
  vae=$(grep -o '"vae_dir": *"[^"]*"' "$fcfg" | sed 's/.*: *"//; s/"$//')
  "$bin" train ship --vae "$(dirname "$fcfg")/${vae:?no vae_dir in $fcfg}" --flow "$st" --out assets/default-model
  ;;
*)
  echo "unknown: $kind (vae, flow or ship)" >&2
  exit 2
  ;;
esac
