# The two commands a fresh machine needs: `make demo` and `make test` (each sets up .venv first).
VENV ?= .venv
OUT ?= out/demo

.PHONY: setup demo test bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh $(VENV)
	touch $@

demo: setup
	$(VENV)/bin/slam-pr simulate --world orchard --sensor vlp32 --laps 2 --out $(OUT)
	$(VENV)/bin/slam-pr map $(OUT)/orchard_vlp32.bag --segments $(OUT)/segments.geojson --out $(OUT)/map  # rows drawn in WGS84, placed by the bag's GNSS
	$(VENV)/bin/slam-pr evaluate $(OUT)/map --reference $(OUT)/ground_truth.tum

# Test workers: one per core, at most 4 (each loads torch and builds its own simulated worlds).
JOBS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); [ $$n -gt 4 ] && n=4; echo $$n)

test: setup
	$(VENV)/bin/python -m pytest -n $(JOBS) --dist loadfile --no-loadscope-reorder  # a file's tests share a worker; slow files first (conftest)

bench: setup
	$(VENV)/bin/pip install -q -e ".[peers]"  # KISS-SLAM, the side-by-side peer
	$(VENV)/bin/python scripts/bench_sim.py
	$(VENV)/bin/python scripts/bench_map.py
	$(VENV)/bin/python scripts/bench_suite.py

clean:
	rm -rf out .pytest_cache
