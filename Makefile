# Two commands on a fresh machine:  `make demo` (the main job on synthetic data) and `make test`.
# Both create .venv and install the project into it on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= demo_out

.PHONY: demo test test-all lint bench mutation clean-venv

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The exact torch builds the suite runs against first (pip takes them from this machine's
	# disk), then the project with its train and dev extras.
	$(PY) -m pip install -q torch==2.14.1 torchvision==0.29.1
	$(PY) -m pip install -q -e '.[train,dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/bddoia demo --out $(OUT) --force

test: $(STAMP)
	$(PY) -m pytest -q

test-all: $(STAMP)
	$(PY) -m pytest -q -m ''

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) -m pip install -q -e '.[train,dev,bench]'
	$(PY) benchmarks/bench_clean.py

# Mutation testing of the modules that hold the rules ([tool.mutmut] in pyproject.toml; report and
# survivors in docs/MUTATION.md). Not part of `make test`. mutmut names a mutant by its file's path,
# so it runs in a copy of the tree laid out as the package installs (model/, pipelines/, reports/
# under bddoia_tools/). MUTATION_FROM=REV copies a commit instead of the working tree.
# MUTATION_MODULES (paths in the copy, e.g. bddoia_tools/pipelines/metrics.py) and MUTATION_TESTS
# replace the modules and the test selection (those tests must pass before mutating). Writes
# $(MUTATION_DIR)/report.txt: killed/total per module, then every mutant not killed
# (`cd $(MUTATION_DIR) && mutmut show NAME` prints its diff).
MUTATION_DIR ?= .mutation
MUTATION_FROM ?=
MUTATION_MODULES ?=
MUTATION_TESTS ?=
# mutmut's test processes at once (default: one per CPU)
MUTATION_CHILDREN ?=
# docs too: the package links to it (bddoia_tools/docs)
MUTATION_PATHS := bddoia_tools model pipelines reports tests docs pyproject.toml
MUTMUT := $(abspath $(VENV))/bin/mutmut
# Sets one list of the copy's [tool.mutmut] (argv: pyproject.toml, key, values).
MUTATION_SET = import re, sys; p, key, *vals = sys.argv[1:]; \
  sel = ", ".join(repr(v) for v in vals); \
  t = re.sub(r"(?s)\n" + key + r" = \[.*?\]", "\n" + key + " = [" + sel + "]", open(p).read(), count=1); \
  open(p, "w").write(t)

mutation: $(STAMP)
	$(PY) -m pip install -q -e '.[train,dev,mutation]'
	rm -rf $(MUTATION_DIR) && mkdir -p $(MUTATION_DIR)
	$(if $(MUTATION_FROM),git archive $(MUTATION_FROM) -- $(MUTATION_PATHS),\
	  git ls-files -co --exclude-standard -- $(MUTATION_PATHS) | tar -cf - -T -) \
	  | tar -xf - -C $(MUTATION_DIR)
	cd $(MUTATION_DIR) && for d in model pipelines reports; do mv $$d bddoia_tools/$$d; done
	$(if $(MUTATION_MODULES),$(PY) -c '$(MUTATION_SET)' $(MUTATION_DIR)/pyproject.toml \
	  only_mutate $(MUTATION_MODULES))
	$(if $(MUTATION_TESTS),$(PY) -c '$(MUTATION_SET)' $(MUTATION_DIR)/pyproject.toml \
	  pytest_add_cli_args_test_selection $(MUTATION_TESTS))
	cd $(MUTATION_DIR) && nice -n 10 $(MUTMUT) run $(if $(MUTATION_CHILDREN),--max-children $(MUTATION_CHILDREN)) > run.log 2>&1 || { tail -c 2000 run.log; exit 1; }
	cd $(MUTATION_DIR) && $(MUTMUT) results --all true > results.txt
	cd $(MUTATION_DIR) && awk '$$2 == "not" { next } { m = $$1; sub(/\.x(_|ǁ).*/, "", m); \
	    total[m]++; if ($$2 == "killed") killed[m]++; else left[++n] = $$0 } \
	  END { printf "%-45s %7s %7s\n", "module", "killed", "total"; \
	    for (m in total) printf "%-45s %7d %7d\n", m, killed[m], total[m] | "sort"; close("sort"); \
	    print "\nnot killed:"; for (i = 1; i <= n; i++) print left[i] }' results.txt > report.txt
	cat $(MUTATION_DIR)/report.txt

clean-venv:
	rm -rf $(VENV)
