# The two commands of the README's quick start; both set up .venv on their own.
.PHONY: demo test lint bench clean-cache venv
OUT ?= out/demo

venv:
	@bash scripts/bootstrap.sh

demo: venv
	.venv/bin/lpguide demo --out $(OUT)

test: venv
	.venv/bin/python -m pytest -q

lint: venv
	.venv/bin/ruff check lpguide sim lpguide_cli tests benchmarks

bench: venv
	.venv/bin/lpguide bench
	.venv/bin/python benchmarks/foundation.py
	.venv/bin/python benchmarks/ultrasound_fps.py
	.venv/bin/python benchmarks/edges.py --loop-frames 3
	.venv/bin/python benchmarks/plus_reconstruction.py
	.venv/bin/python benchmarks/process_memory.py
