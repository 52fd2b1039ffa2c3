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

# The MPC's compiled kernels (service/native.py): C++ against the venv's Pinocchio (headers,
# libraries and Eigen from its cmeel wheels). Each object is rebuilt when its source or the venv
# changes. The Pinocchio part is compiled for the wheels' baseline ISA (its Eigen types are
# shared with libpinocchio); the discretization and the QP condensing, which include neither,
# for this machine's vector units.
NATIVE_DIR := build/native
NATIVE := $(NATIVE_DIR)/libarcher_native.so
NATIVE_OBJECTS := $(NATIVE_DIR)/native_rollout.o $(NATIVE_DIR)/native_expm.o $(NATIVE_DIR)/native_condense.o $(NATIVE_DIR)/native_pass.o \
	$(NATIVE_DIR)/native_osqp.o
CXX ?= g++
CXXFLAGS_NATIVE := -std=c++17 -fPIC -Wall -Wextra
NATIVE_DEFINES := -DNDEBUG -DPINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION -DBOOST_MPL_LIMIT_LIST_SIZE=30 \
	-DBOOST_MPL_LIMIT_VECTOR_SIZE=30 -DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS -DBOOST_FUSION_INVOKE_MAX_ARITY=12
CMEEL_PREFIX = $$($(BIN)/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/cmeel.prefix

native: $(NATIVE)

$(NATIVE_DIR)/.compiler:
	@command -v $(CXX) >/dev/null || { echo "make native: no C++ compiler ($(CXX)); install g++ (Debian: apt-get install g++)" >&2; exit 1; }
	@mkdir -p $(@D) && touch $@

$(NATIVE_DIR)/native_rollout.o: service/native_rollout.cpp $(STAMP) | $(NATIVE_DIR)/.compiler
	@echo "== compiling $< against Pinocchio (about 3 min on 2 cores, once)"
	@prefix=$(CMEEL_PREFIX); $(CXX) -O2 $(CXXFLAGS_NATIVE) -Wno-deprecated-declarations -Wno-maybe-uninitialized $(NATIVE_DEFINES) \
		-isystem $$prefix/include -isystem $$prefix/include/eigen3 -c $< -o $@

$(NATIVE_DIR)/%.o: service/%.cpp | $(NATIVE_DIR)/.compiler
	$(CXX) -O3 -march=native $(CXXFLAGS_NATIVE) -c $< -o $@

$(NATIVE): $(NATIVE_OBJECTS)
	@prefix=$(CMEEL_PREFIX); $(CXX) -shared $^ -o $@.tmp -L$$prefix/lib -lpinocchio_default -lboost_serialization -ldl \
		-Wl,-rpath,$$prefix/lib
	@mv $@.tmp $@

up: $(STAMP) $(NATIVE)
	$(BIN)/archer up --profile sim $(ARGS)

test: $(STAMP) $(NATIVE)
	$(BIN)/python -m pytest -q $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports

bench: $(STAMP) $(NATIVE)
	$(BIN)/archer bench all --json

clean:
	rm -rf $(VENV) build .pytest_cache .mypy_cache .ruff_cache
