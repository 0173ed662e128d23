#!/usr/bin/env bash
# Regenerates the bundled sample logs: a physical Halbach matrix (magpylib) with magnet
# fabrication errors (1% remanence spread, 1 deg direction, 0.05 mm position; seed 7),
# sensors with 1 mV noise, 5 mV offsets, 0.5% gain and 0.2 deg misalignment errors.
#   bash sample_data/regenerate.sh            (from the project root; ~3 min the first time,
#                                              the field table is then cached)
set -euo pipefail
cd "$(dirname "$0")"
M="${MAGPIPE:-../.venv/bin/magpipe}"
ARRAY="--field halbach --remanence-spread 0.01 --direction-error-deg 1 --magnet-pos-error-mm 0.05 --magnet-seed 7"
SENSORS="--noise-mv 1 --offset-mv 5 --gain-error 0.005 --misalign-deg 0.2"
# calibration raster over two pitches with +-5 deg rotation (fit and calibration data)
$M simulate --layout kawato3.json --trajectory raster --rate 300 --duration 150 --seed 1 $ARRAY $SENSORS -o raster.parquet
# a test run: 4 mm steps with standstill, then 10 um steps (Kawato-Kim Figs. 6-7)
$M simulate --layout kawato3.json --trajectory steps --rate 800 --duration 10 --seed 2 $ARRAY $SENSORS -o steps.parquet
# a circle with +-5 deg rotation (held out from the calibration)
$M simulate --layout kawato3.json --trajectory circle --rate 800 --duration 10 --seed 3 $ARRAY $SENSORS -o circle.parquet
# the patent's four linear Bz sensors: a raster to fit and a zigzag to estimate
$M simulate --layout linear4.json --trajectory raster --rate 200 --duration 60 --seed 4 $ARRAY $SENSORS -o linear4_raster.parquet
$M simulate --layout linear4.json --trajectory zigzag --rate 800 --duration 5 --seed 5 $ARRAY $SENSORS -o linear4_zigzag.parquet
# Trumper's crossed matrix (a product field: readings repeat every (p/2, p/2)) at a 2.5 mm gap,
# under a head built to ordinary tolerances (+-20 mV offsets, +-2 % gains, +-0.1 mm positions,
# channel axes up to 1 deg off in and out of plane)
CROSSED="--field halbach --pattern crossed --gap-mm 2.5 --remanence-spread 0.01 --direction-error-deg 1 --magnet-pos-error-mm 0.05 --magnet-seed 7"
HEAD="--noise-mv 1 --offset-mv 20 --gain-error 0.02 --sensor-pos-error-mm 0.1 --axis-error-deg 1 --tilt-deg 1 --uniform-errors --sensor-seed 3"
$M simulate --layout kawato3.json --trajectory raster --rate 300 --duration 150 --seed 11 $CROSSED $HEAD -o crossed_raster.parquet
$M simulate --layout kawato3.json --trajectory circle --rate 800 --duration 10 --seed 12 $CROSSED $HEAD -o crossed_circle.parquet
$M simulate --layout kawato3.json --trajectory rotation --rate 800 --duration 10 --seed 13 $CROSSED $HEAD -o crossed_rotation.parquet
$M simulate --layout kawato3.json --trajectory sweeps --rate 100 --duration 4 --seed 14 $CROSSED $HEAD -o crossed_sweeps.parquet
ls -l *.parquet
