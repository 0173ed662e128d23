PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install precompile demo test bench bench-batch lint clean clean-cache fresh-cache

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev,dask]'
	$(BIN)/python -m magpipe.precompile
	touch $(STAMP)

# every solver's kernels compiled and cached beside the sources (make install does it once;
# again after clean-cache, or after fresh-cache dropped stale caches)
precompile:
	$(BIN)/python -m magpipe.precompile

MP := $(BIN)/magpipe
SD := sample_data
H := 1,2,3,4,5,7,9

# The whole pipeline on the bundled Halbach-matrix logs: fit on the calibration raster,
# calibrate (field maps and a 2D table), then estimate and report held-out runs.
demo: install
	@mkdir -p out
	$(MP) fit $(SD)/raster.parquet --terms full --harmonics $(H) -o out/model.json
	$(MP) calibrate --reference $(SD)/raster.parquet --kind field --model out/model.json --map-step-mm 1 -o out/model_field.json
	$(MP) estimate $(SD)/raster.parquet --model out/model.json --dof 3 -o out/raster_nls.parquet
	$(MP) calibrate out/raster_nls.parquet --reference $(SD)/raster.parquet --cell-mm 2 --fill nearest -o out/caltable.parquet
	@for s in nls glsdc ekf ukf; do \
	  echo "$(MP) estimate $(SD)/circle.parquet --model out/model.json --solver $$s --dof 3 -o out/circle_$$s.parquet"; \
	  $(MP) estimate $(SD)/circle.parquet --model out/model.json --solver $$s --dof 3 -o out/circle_$$s.parquet || exit 1; \
	done
	$(MP) estimate $(SD)/circle.parquet --model out/model_field.json --dof 3 -o out/circle_nls_fieldcal.parquet
	$(MP) estimate $(SD)/circle.parquet --model out/model.json --dof 3 --caltable out/caltable.parquet -o out/circle_nls_lut.parquet
	$(MP) report out/circle_nls.parquet out/circle_glsdc.parquet out/circle_ekf.parquet out/circle_ukf.parquet \
	  out/circle_nls_lut.parquet out/circle_nls_fieldcal.parquet --reference $(SD)/circle.parquet \
	  --noise-mv 1 -o out/report_circle.parquet --json out/summary_circle.json --mcap out/report_circle.mcap --plots out/plots_circle
	$(MP) fit $(SD)/linear4_raster.parquet --terms auto --harmonics auto -o out/model_linear4.json
	$(MP) estimate $(SD)/linear4_zigzag.parquet --model out/model_linear4.json --solver ukf -o out/linear4_ukf.parquet
	$(MP) report out/linear4_ukf.parquet --reference $(SD)/linear4_zigzag.parquet -o out/report_linear4.parquet
	@echo "demo outputs are in out/ (models, trajectories, reports, MCAP for Foxglove, plots)"

clean-cache:
	find magpipe -name '*.nbi' -delete -o -name '*.nbc' -delete

# numba keys a cached kernel on its own file only: a change in a callee's module leaves it
# stale.  Where a module with kernels is newer than the oldest cache index, drop them all.
fresh-cache:
	@oldest=$$(find magpipe -name '*.nbi' -printf '%T@ %p\n' | sort -n | head -1 | cut -d' ' -f2); \
	if [ -n "$$oldest" ] && [ -n "$$(find $$(grep -rl njit magpipe --include='*.py') -newer "$$oldest")" ]; then \
	  echo "sources changed since numba cached its kernels: clearing the caches"; \
	  find magpipe -name '*.nbi' -delete -o -name '*.nbc' -delete; \
	fi

test: install fresh-cache
	$(BIN)/python -m pytest -q

bench: install bench-batch
	$(BIN)/python benchmarks/run.py
	$(BIN)/python benchmarks/ingest.py
	$(BIN)/python benchmarks/process.py

# magpipe batch with 1 and 2 dask workers on 4 logs of 10 s (wall time; also part of bench)
bench-batch: install
	$(BIN)/python benchmarks/batch.py

lint: install
	$(BIN)/ruff check magpipe tests benchmarks
	$(BIN)/ruff format --check magpipe tests benchmarks

clean:
	rm -rf out .pytest_cache
