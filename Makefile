# One entry point for learners, instructors, maintainers and CI. See README.md.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# Builds, tests and grading stay quiet: no progress bars (rlcourse.core.show_progress).
export RLCOURSE_PROGRESS := 0
# nbgrader runs alembic (its gradebook migrations) from PATH.
export PATH := $(CURDIR)/$(BIN):$(PATH)
# Small MLPs on two cores: one BLAS thread per process is faster and keeps parallel jobs fair.
export OMP_NUM_THREADS := 1

ASSIGNMENTS := $(notdir $(wildcard solutions/*))

.PHONY: book test test-grading lint exercises lock bench bench-course bench-grading robustness clean

# The virtual environment, installed from the project's own files and rebuilt when they change.
$(BIN)/.installed: pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c requirements.lock -e '.[dev]'
	touch $@

# Execute every chapter (cached in book/_build/.jupyter_cache), one per core at a time, and build
# the HTML book: `jupyter-book build book --warningiserror --keep-going` with Sphinx's parallel
# read (book/build.py). A warning (a failing cell, a broken reference) fails the build.
book: $(BIN)/.installed
	$(BIN)/python book/build.py

lint: $(BIN)/.installed
	$(BIN)/ruff check rlcourse tests benchmarks book/_ext book/build.py jupyterhub

# Every check: lint, the executed book, then pytest (units, autograder round trip, browser).
# pytest's exit 5 means it collected no test at all, which here always means something broke.
test: $(BIN)/.installed lint book
	$(BIN)/pytest -n 2 --dist loadgroup --no-loadscope-reorder -q --durations=25; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: the test suite is missing"; fi; \
	exit $$rc

# Grading that holds (tests/test_submissions.py, part of `make test`) alone: every bad submission
# of the corpus through `rlcourse check` and nbgrader, and a class (a student per case) through the exchange.
test-grading: $(BIN)/.installed
	$(BIN)/pytest -n 2 --dist loadgroup --no-loadscope-reorder -q tests/test_submissions.py

# Regenerate every learner release in exercises/ from its nbgrader source in solutions/.
exercises: $(BIN)/.installed
	for a in $(ASSIGNMENTS); do \
	  $(BIN)/nbgrader generate_assignment $$a --force --quiet \
	    --CourseDirectory.db_url=sqlite:///$$(mktemp -u /tmp/rlcourse-gb-XXXX).db || exit 1; \
	done

# Re-resolve the pinned versions from pyproject.toml in a throwaway venv, then check that the new
# lock installs from PyPI on every platform a learner brings (tests/test_install.py). A local
# version label ("+cpu": this machine's torch wheel) names a build PyPI does not have: it is
# stripped, and "torch==2.13.0" still matches the local build here.
lock: $(BIN)/.installed
	rm -rf /tmp/rlcourse-lock && $(PYTHON) -m venv /tmp/rlcourse-lock
	/tmp/rlcourse-lock/bin/pip install --quiet -e '.[dev,bench]'
	/tmp/rlcourse-lock/bin/pip freeze --exclude-editable \
	  | sed -E 's/^([^=]+==[^+]+)\+.*$$/\1/' > requirements.lock
	$(BIN)/pytest -q tests/test_install.py

# Side-by-side benchmarks, not part of `make test`: run them on an otherwise idle machine. Each
# prints its table, saves JSON in benchmarks/results/ and regenerates book/appendix_speed.md.
# Options go in BENCH_ARGS, e.g. make bench BENCH_ARGS="--seeds 3 --tasks ppo,sac" (default: 10 seeds, IQMs with 95 % intervals).
# bench: rlcourse's agents against Stable-Baselines3 (the `bench` extra), interleaved by seed;
# then a cProfile run of each library on every task whose target was missed.
bench: $(BIN)/.installed
	$(BIN)/python -c "import stable_baselines3" 2>/dev/null || \
	  $(BIN)/pip install --quiet -c requirements.lock -e '.[dev,bench]'
	$(BIN)/python -m benchmarks $(BENCH_ARGS)
	$(BIN)/python -m benchmarks.profile

# bench-course: the book's cold build and warm rebuild, each chapter, autograding each assignment.
bench-course: $(BIN)/.installed
	$(BIN)/python -m benchmarks.course $(BENCH_ARGS)

# bench-grading: a class (the solution handed in by 6 students) graded by `rlcourse grade` with 1
# and with 2 workers, 3 times each in turn, every assignment: notebooks per minute.
bench-grading: $(BIN)/.installed
	$(BIN)/python -m benchmarks.grading $(BENCH_ARGS)

# robustness: every book assertion, every exercise's training check and every `training` test over
# many seeds and in settings that change the floating-point path as another CPU would (several
# hours); prints the pass rates, saves benchmarks/results/robustness.json and regenerates
# book/appendix_robustness.md. Not part of `make test`.
robustness: $(BIN)/.installed
	$(BIN)/python -m benchmarks.robustness $(BENCH_ARGS)

clean:
	rm -rf book/_build
