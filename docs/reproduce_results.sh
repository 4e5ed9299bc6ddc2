#!/usr/bin/env bash
# Every run behind docs/results.md and the README's results, into ROOT (default runs/results),
# then the documents regenerated from them:
#
#   bash docs/reproduce_results.sh [ROOT]
#   PROFILE=quick bash docs/reproduce_results.sh [ROOT]
#
# PROFILE=full (the default) runs every section at its full seed count; PROFILE=quick runs
# fewer seeds and leaves out the random family, the geometry sweeps and energy_nmpc (about
# an hour on 2 cores). docs/results.md says which profile, commit and seeds its numbers come from.
# Resumable: a finished run (same scenario, overrides, seed and code) is reused, so an
# interrupted reproduction continues where it stopped. On the project's 2-core VM the whole
# takes several hours (each step prints its own progress); every step writes its own folder,
# and docs/make_results.py reads them all (a missing folder leaves its section out, saying so).
set -euo pipefail
cd "$(dirname "$0")/.."
root=${1:-runs/results}
cosim=${COSIM:-.venv/bin/cosim}
python=${PYTHON:-.venv/bin/python}
profile=${PROFILE:-full}
case $profile in
    full)  compare=1-20 front=1-5 idle=1-20 psi=1-20 cbf=1-20 measured=1-10 wide=1 ;;
    quick) compare=1-10 front=1-3 idle=1-5 psi=1-5 cbf=1-5 measured=1-5 wide=0 ;;
    *) echo "reproduce_results.sh: PROFILE must be full or quick, not '$profile'" >&2; exit 2 ;;
esac
mkdir -p "$root"
echo "$(git rev-parse --short HEAD) $(date -u +%Y-%m-%d) $profile" > "$root/REPRODUCED"

# The paper's two scenarios, all six methods, both power policies.
$cosim compare scenarios/scenario1.toml --seeds $compare --out "$root/compare-scenario1"
$cosim compare scenarios/scenario2.toml --seeds $compare --out "$root/compare-scenario2"
# Energy against time: every method's time knob swept (experiments/pareto.py).
$cosim compare scenarios/scenario1.toml --seeds $front --pareto --out "$root/pareto-scenario1"
$cosim compare scenarios/scenario2.toml --seeds $front --pareto --out "$root/pareto-scenario2"
# A price of time: the Pioneer 3-DX's idle power (docs/model.md, "Energy").
$cosim compare scenarios/scenario1.toml --seeds $idle --set robot.idle_power_W=12.6 --out "$root/idle-scenario1"
$cosim compare scenarios/scenario2.toml --seeds $idle --set robot.idle_power_W=12.6 --out "$root/idle-scenario2"
if [ "$wide" = 1 ]; then
    # A random family the methods were not designed on.
    $cosim compare --random-scenarios 20 --out "$root/compare-random-20"
    # Where the paper's numbers come from: the base station moved along the diagonal, two K-factors.
    $cosim sweep scenarios/scenario1.toml \
        --grid 'base_station.position=[2.5,2.5],[1.5,1.5],[1.0,1.0],[0.0,0.0],[-2.5,-2.5],[-5.0,-5.0]' \
        --grid channel.nlos_K_dB=7,20 --methods proposed motion_baseline comm_baseline --seeds 1-8 \
        --out "$root/geometry-scenario1"
    $cosim sweep scenarios/scenario2.toml \
        --grid 'base_station.position=[7.5,3.5],[8.5,2.1],[10.0,0.0],[12.5,-3.5],[15.0,-7.0]' \
        --grid channel.nlos_K_dB=7,20 --methods proposed motion_baseline comm_baseline --seeds 1-8 \
        --out "$root/geometry-scenario2"
fi
# The incoming data rate (the paper's Fig. 4).
$cosim sweep scenarios/scenario2.toml --grid buffer.psi_Mbps=100,500,1000 --seeds $psi \
    --out "$root/psi-scenario2"
# The safety filter's ablation, on the layout where people converge on the detour.
$cosim sweep scenarios/scenario2_spread.toml --psi-Mbps 1000 --grid safety.enabled=true,false \
    --seeds $cbf --out "$root/cbf-scenario2_spread"
# A measured channel (IMMERSE pedestrian blockage; docs/traces.md).
mkdir -p traces
$cosim trace import data/immerse/pedestrian_track1_run0_UE_A_5G_prx_rsrp.csv --format series \
    --sample-interval-s 0.001 --out traces/immerse_pedestrian_run0.csv
$cosim compare scenarios/scenario1_pedestrian.toml --seeds $measured --out "$root/compare-scenario1_pedestrian"
if [ "$wide" = 1 ]; then
    # Beyond the paper: energy_nmpc (opt-in, docs/model.md) against the proposed method at
    # the proposed run's arrival, and its energy-time front beside the references' above.
    for key in scenario1 scenario2; do
        $cosim compare scenarios/$key.toml --seeds $compare --methods proposed energy_nmpc \
            --out "$root/energy-$key"
        $cosim compare scenarios/$key.toml --seeds $front --pareto --methods proposed energy_nmpc \
            --out "$root/energy-pareto-$key"
        # Against the best fixed-rate plan arriving no later, paired over every seed.
        $cosim compare scenarios/$key.toml --seeds $compare --matched \
            --methods proposed best_fixed_rate energy_nmpc --out "$root/energy-matched-$key"
    done
    # The paper's behaviour at low and high psi, on energy_nmpc's traces.
    $cosim sweep scenarios/scenario2.toml --grid buffer.psi_Mbps=100,1000 --methods energy_nmpc \
        --seeds $psi --out "$root/energy-psi-scenario2"
    # The same on the random family, one scenario (and its seed k) at a time: the matched
    # runs need one scenario file each.
    mkdir -p "$root/energy-matched-random"
    for k in $(seq 1 20); do
        [ -f "$root/energy-matched-random/random-$k.toml" ] || \
            $cosim scenario random --seed $k --out "$root/energy-matched-random/random-$k.toml"
        $cosim compare "$root/energy-matched-random/random-$k.toml" --seeds $k --matched \
            --methods proposed best_fixed_rate energy_nmpc --out "$root/energy-matched-random/random-$k"
    done
fi

$python docs/make_results.py "$root"
