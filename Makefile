# archer: the two commands are `make up` and `make test`; both build .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: up test lint bench clean venv native

venv: $(STAMP)

$(STAMP): requirements.lock pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -r requirements.lock
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	@touch $(STAMP)

# The MPC's compiled rollout kernel (service/native.py): C++ against the venv's Pinocchio
# (headers, libraries and Eigen from its cmeel wheels). Rebuilt when its source or the venv changes.
NATIVE := build/native/libarcher_native.so
CXX ?= g++
NATIVE_DEFINES := -DNDEBUG -DPINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION -DBOOST_MPL_LIMIT_LIST_SIZE=30 \
	-DBOOST_MPL_LIMIT_VECTOR_SIZE=30 -DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS -DBOOST_FUSION_INVOKE_MAX_ARITY=12

native: $(NATIVE)

# The Pinocchio part is compiled for the wheels' baseline ISA (its Eigen types are shared with
# libpinocchio); the discretization, which includes neither, for this machine's vector units.
$(NATIVE): service/native_rollout.cpp service/native_expm.cpp $(STAMP)
	@command -v $(CXX) >/dev/null || { echo "make native: no C++ compiler ($(CXX)); install g++ (Debian: apt-get install g++)" >&2; exit 1; }
	@mkdir -p $(@D)
	@echo "== building the native rollout kernel $@ (about 3 min on 2 cores, once)"
	@prefix=$$($(BIN)/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/cmeel.prefix; \
	$(CXX) -O2 -std=c++17 -fPIC -Wall -Wextra -Wno-deprecated-declarations $(NATIVE_DEFINES) \
		-isystem $$prefix/include -isystem $$prefix/include/eigen3 -c service/native_rollout.cpp -o $(@D)/native_rollout.o && \
	$(CXX) -O3 -march=native -std=c++17 -fPIC -Wall -Wextra -c service/native_expm.cpp -o $(@D)/native_expm.o && \
	$(CXX) -shared $(@D)/native_rollout.o $(@D)/native_expm.o -o $@.tmp \
		-L$$prefix/lib -lpinocchio_default -lboost_serialization -Wl,-rpath,$$prefix/lib
	@mv $@.tmp $@

up: $(STAMP) $(NATIVE)
	$(BIN)/archer up --profile sim $(ARGS)

test: $(STAMP) $(NATIVE)
	$(BIN)/python -m pytest -q $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: $(STAMP) $(NATIVE)
	$(BIN)/archer bench all --json

clean:
	rm -rf $(VENV) build .pytest_cache .mypy_cache .ruff_cache
