#!/bin/sh
# Regenerates the short simulated sessions in bags/ (see README.md). Same seed, same bags.
set -e
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
export PYTHONPATH="$(cd .. && pwd)${PYTHONPATH:+:$PYTHONPATH}"
rm -rf flexion_10s.bag free_10s.bag elevation_left_gyro_8s.bag
$PY -m wimu_ros.cli simulate flexion_10s.bag --protocol flexion --duration 10 --seed 1
$PY -m wimu_ros.cli simulate free_10s.bag --protocol free --duration 10 --seed 2
$PY -m wimu_ros.cli simulate elevation_left_gyro_8s.bag --protocol elevation --duration 8 \
    --side left --gyro --seed 3
