# The two commands of the README's quick start; both set up .venv on their own.
.PHONY: demo test test-fast lint bench clean-cache venv
OUT ?= out/demo

venv:
	@bash scripts/bootstrap.sh

demo: venv
	.venv/bin/lpguide demo --out $(OUT)

test: venv
	.venv/bin/python -m pytest -q -n 2 --dist loadfile

lint: venv
	.venv/bin/ruff check lpguide sim experiments lpguide_cli tests

bench: venv
	.venv/bin/lpguide bench --all

clean-cache: venv
	.venv/bin/lpguide cache clear

test-fast: venv
	.venv/bin/python -m pytest -q -n 2 --dist loadfile -m "not slow"
