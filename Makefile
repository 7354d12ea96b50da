# tower-inspect: the pipeline as a graph of file targets.
#
#   make report PROJECT=cet-iasi                        a sample project under sample_projects/
#   make report PROJECT_DIR=/any/folder BUILD_DIR=/out  a project folder anywhere
#
# Every stage output is a real file target: a second run with nothing changed does nothing,
# and touching an input (or a stage's code) re-runs exactly what depends on it.
# The first call creates .venv from requirements.txt (behind a stamp file).

ROOT := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))

# A project or build folder whose path holds a space cannot be a Make target: such a call runs again
# through links without spaces (tools/linked-make.sh); everything below sees paths without spaces.
empty :=
space := $(empty) $(empty)
ifneq ($(findstring $(space),$(PROJECT_DIR)$(BUILD_DIR)),)
GOALS := $(or $(MAKECMDGOALS),help)
.PHONY: $(GOALS)
$(GOALS):
	@$(ROOT)/tools/linked-make.sh "$(ROOT)" "$(PROJECT_DIR)" "$(BUILD_DIR)" $(MAKE) --no-print-directory $@
else

ifdef PROJECT_DIR
PROJECT ?= $(notdir $(abspath $(PROJECT_DIR)))
else
PROJECT ?= cet-iasi
PROJECT_DIR := $(ROOT)/sample_projects/$(PROJECT)
endif
BUILD_DIR ?= $(ROOT)/build/$(PROJECT)

PYTHON ?= python3
VENV := $(ROOT)/.venv
PY := $(VENV)/bin/python
VENV_STAMP := $(VENV)/.requirements-stamp
SYSDEPS_STAMP := $(VENV)/.sysdeps-stamp
RUN := PYTHONPATH=$(ROOT) $(PY) -m pipeline
STAGE_GOALS := measure import triangulate calibrate fit compare epoch assess render report imperfections

# The settings and the code's imports are read while this Makefile is read, with the venv's Python: on the first
# call of a fresh clone there is none yet, so the venv is made first and the goals run again in a make that has it
# (else [monitoring] previous would be unknown to this one: the comparison left out, render failing).
ifeq ($(wildcard $(VENV_STAMP)),)
ifneq ($(filter $(STAGE_GOALS) $(BUILD_DIR)/%,$(MAKECMDGOALS)),)
FIRST_CALL := yes
endif
endif
ifdef FIRST_CALL
.PHONY: $(MAKECMDGOALS)
$(MAKECMDGOALS):
	@$(MAKE) --no-print-directory venv
	@$(MAKE) --no-print-directory $@
else

# a project of photographs (images/, CONTRACT.md "Photographs") is imported from what the measure stage found in them
HAS_IMAGES := $(wildcard $(PROJECT_DIR)/images)
MEASURE_OUT := $(BUILD_DIR)/measure/observations.csv
MEASURE_ALL := $(MEASURE_OUT) $(addprefix $(BUILD_DIR)/measure/,detections.parquet orientations.parquet summary.json)
INPUTS := $(PROJECT_DIR)/project.toml $(if $(HAS_IMAGES),$(MEASURE_OUT),$(PROJECT_DIR)/observations.csv) \
          $(wildcard $(PROJECT_DIR)/distances.csv $(PROJECT_DIR)/control.csv)

# project.toml split into one file per table (build/<project>/settings/<table>.json), each rewritten only
# when its content changes: a stage depends on the tables it reads and on nothing else of project.toml.
# The split runs while this Makefile is read, so that Make compares the files' times as they are now;
# an invalid project.toml stops here with the pipeline's one-line message.
SETTINGS_DIR := $(BUILD_DIR)/settings
# the code each stage runs, from the package's imports, and the settings tables it declares (pipeline/codedeps.py):
# CODE_<stage> and SETTINGS_<stage>, written while this Makefile is read (rewritten only when it changes), so that
# touching any module a stage imports, or a table it reads, re-runs it
CODE_DEPS := $(VENV)/code-deps.mk
ifneq ($(filter $(STAGE_GOALS) $(BUILD_DIR)/%,$(MAKECMDGOALS)),)
ifneq ($(wildcard $(VENV_STAMP)),)
SETTINGS_ERROR := $(shell PYTHONPATH=$(ROOT) $(PY) -m pipeline settings $(PROJECT_DIR) --out $(SETTINGS_DIR) 2>&1 >/dev/null | tail -1)
ifneq ($(SETTINGS_ERROR),)
$(error $(SETTINGS_ERROR))
endif
# (only when a module of the package is newer than the fragment, which is touched whenever it is written or checked:
# a second or so saved on every call of make)
CODE_DEPS_STALE := $(if $(wildcard $(CODE_DEPS)),$(shell find $(ROOT)/pipeline -name '*.py' -newer $(CODE_DEPS) -print -quit),yes)
ifneq ($(CODE_DEPS_STALE),)
CODE_DEPS_ERROR := $(shell PYTHONPATH=$(ROOT) $(PY) -m pipeline code-deps --out $(CODE_DEPS) 2>&1 >/dev/null | tail -1)
ifneq ($(CODE_DEPS_ERROR),)
$(error $(CODE_DEPS_ERROR))
endif
endif
endif
endif
-include $(CODE_DEPS)
settings = $(addprefix $(SETTINGS_DIR)/,$(addsuffix .json,$(1)))
ALL_SETTINGS := $(call settings,$(SETTINGS_report))

# [monitoring] previous: the earlier epoch, built beside this build folder under its folder's name (CONTRACT.md),
# PREV_DIR and PREV_BUILD as the settings split resolved them (on the file system, through links where a path has
# a space: pipeline/io/epochs.py), both empty without one
-include $(SETTINGS_DIR)/previous.mk
PREVIOUS := $(PREV_DIR)

PKG := $(ROOT)/pipeline

IMPORT_OUT := $(BUILD_DIR)/import/observations.parquet
TRIANGULATE_OUT := $(BUILD_DIR)/triangulate/points.parquet
CALIBRATE_OUT := $(BUILD_DIR)/calibrate/points.parquet
FIT_OUT := $(BUILD_DIR)/fit/deviations.parquet
COMPARE_OUT := $(BUILD_DIR)/compare/displacements.parquet
ASSESS_OUT := $(BUILD_DIR)/assess/findings.json
RENDER_OUT := $(BUILD_DIR)/render/figures.json
REPORT_OUT := $(BUILD_DIR)/report.pdf
# every other file a stage writes: grouped with its target (&:), so that a deleted one is rebuilt
IMPORT_ALSO := $(addprefix $(BUILD_DIR)/import/,stations.parquet cameras.parquet points.parquet distances.parquet \
               control.parquet project.json summary.json)
block_also = $(addprefix $(BUILD_DIR)/$(1)/,stations.parquet station_covariance.parquet residuals.parquet summary.json)
FIT_ALSO := $(addprefix $(BUILD_DIR)/fit/,shape.json local.parquet neighbours.parquet)
RENDER_ALSO := $(addprefix $(BUILD_DIR)/render/,deviation_grid.csv deviation_surface.vtu profiles.dxf)
REPORT_ALSO := $(addprefix $(BUILD_DIR)/,targets.csv deviation_grid.csv deviation_surface.vtu profiles.dxf) \
               $(if $(PREVIOUS),$(BUILD_DIR)/displacements.csv)
IMPORT_ALL := $(IMPORT_OUT) $(IMPORT_ALSO)
TRIANGULATE_ALL := $(TRIANGULATE_OUT) $(call block_also,triangulate)
CALIBRATE_ALL := $(CALIBRATE_OUT) $(call block_also,calibrate) $(addprefix $(BUILD_DIR)/calibrate/,shape_modes.parquet datum_modes.parquet)
FIT_ALL := $(FIT_OUT) $(FIT_ALSO)
COMPARE_ALL := $(COMPARE_OUT) $(addprefix $(BUILD_DIR)/compare/,summary.json history.parquet)
ASSESS_ALL := $(ASSESS_OUT) $(BUILD_DIR)/assess/zones.parquet
RENDER_ALL := $(RENDER_OUT) $(RENDER_ALSO)
REPORT_ALL := $(REPORT_OUT) $(REPORT_ALSO)

.PHONY: help measure import triangulate calibrate fit compare epoch previous-epoch assess render report imperfections reports test test-fast bench clean venv sysdeps
.DEFAULT_GOAL := help

help: ## list the targets and variables
	@echo "tower-inspect: make <target> [PROJECT=name | PROJECT_DIR=folder BUILD_DIR=folder]"
	@echo
	@grep -E '^[a-z]+:.*## ' $(ROOT)/Makefile | sed -E 's/^([a-z]+):.*## (.*)/  \1\t\2/' | expand -t 17
	@echo
	@echo "Variables:"
	@echo "  PROJECT      a folder under sample_projects/ (default cet-iasi; now: $(PROJECT))"
	@echo "  PROJECT_DIR  any project folder (default sample_projects/PROJECT)"
	@echo "  BUILD_DIR    where the outputs go (default build/PROJECT)"
	@echo "  NODES        imperfections: CSV of node, X, Y, Z (m, tower frame); FIELD=best-fit|design, MAX_OFFSET=1 (m)"
	@echo "  PYTHON       the interpreter that creates .venv (default python3, 3.11 or newer)"

measure: $(if $(HAS_IMAGES),$(MEASURE_ALL),measure-without-images) ## the targets found in the photographs of images/ (build/<project>/measure/)
import: $(IMPORT_ALL) ## validate the project's measurements (build/<project>/import/)
triangulate: $(TRIANGULATE_ALL) ## DLT block triangulation, eq. 2.2-2.12 (PROIECT5)
calibrate: $(CALIBRATE_ALL) ## self-calibrating block adjustment, eq. 3.1-3.12 (ETALON)
fit: $(FIT_ALL) ## best-fitting hyperboloid and deviations, eq. 4.6-4.14 (CONFORM)
compare: $(COMPARE_ALL) ## this epoch against [monitoring] previous: displacements, congruence tests
epoch: $(FIT_ALL) $(if $(PREVIOUS),$(COMPARE_ALL)) ## the fit and, with [monitoring] previous, the comparison (what a later epoch reads)
assess: $(ASSESS_ALL) ## every verdict once: zones of concern, recommendation, next survey (assess/findings.json)
render: $(RENDER_ALL) ## off-screen figures for the report
report: $(REPORT_ALL) ## the PDF inspection report, build/<project>/report.pdf

# the deviation field at an FE model's nodes (docs/fit.md): NODES names its input on the command line, so the
# target runs whenever it is asked for (a second or so), after the fit it reads is brought up to date
ifneq ($(filter imperfections,$(MAKECMDGOALS)),)
ifeq ($(strip $(NODES)),)
$(error make imperfections needs NODES=<csv of node, X, Y, Z in the tower frame, m>: no NODES given)
endif
endif
FIELD ?= best-fit
MAX_OFFSET ?= 1
imperfections: $(FIT_ALL) | $(VENV_STAMP) ## the deviation field at FE nodes, NODES=<csv> (build/<project>/imperfections/)
	$(RUN) imperfections $(PROJECT_DIR) --build $(BUILD_DIR) --nodes '$(NODES)' --field $(FIELD) --max-offset $(MAX_OFFSET)

# every project folder under SURVEYS, built into BUILD_ROOT/<its path under SURVEYS>/, one Make job each
# (fleet.mk, pipeline/fleet.py, docs/operations.md)
SURVEYS ?= $(ROOT)/sample_projects
BUILD_ROOT ?= $(ROOT)/build
reports: | $(VENV_STAMP) $(SYSDEPS_STAMP) ## every project under SURVEYS (default sample_projects/) into BUILD_ROOT, index.csv
	+@$(MAKE) --no-print-directory -f $(ROOT)/fleet.mk reports SURVEYS='$(SURVEYS)' BUILD_ROOT='$(BUILD_ROOT)'

$(ALL_SETTINGS): | $(VENV_STAMP)
	$(RUN) settings $(PROJECT_DIR) --out $(SETTINGS_DIR)

# a simulated project of photographs (sample_projects/cet-iasi-photos) has the recipe of its photographs instead of
# the photographs (tens of megabytes): they are rendered into its images/ first, the stamp written last
RENDER_RECIPE := $(wildcard $(PROJECT_DIR)/truth/render.json)
PHOTOS_STAMP := $(if $(RENDER_RECIPE),$(PROJECT_DIR)/images/.rendered)
$(PHOTOS_STAMP): $(RENDER_RECIPE) $(addprefix $(PKG)/,simulate.py simulate_photographs.py core/measure/synthetic.py) | $(VENV_STAMP)
	$(RUN) photographs $(PROJECT_DIR)

$(MEASURE_ALL) &: $(PHOTOS_STAMP) $(wildcard $(PROJECT_DIR)/images/*) $(wildcard $(PROJECT_DIR)/targets.csv $(PROJECT_DIR)/seeds.csv) \
                $(call settings,$(SETTINGS_measure)) $(CODE_measure) | $(VENV_STAMP)
	$(RUN) measure $(PROJECT_DIR) --build $(BUILD_DIR)

# without images/ the stage says so (one line, exit 2)
.PHONY: measure-without-images
measure-without-images: | $(VENV_STAMP)
	$(RUN) measure $(PROJECT_DIR) --build $(BUILD_DIR)

$(IMPORT_ALL) &: $(filter-out $(PROJECT_DIR)/project.toml,$(INPUTS)) $(call settings,$(SETTINGS_import)) \
               $(CODE_import) | $(VENV_STAMP)
	$(RUN) import $(PROJECT_DIR) --build $(BUILD_DIR)

$(TRIANGULATE_ALL) &: $(IMPORT_ALL) $(call settings,$(SETTINGS_triangulate)) $(CODE_triangulate) | $(VENV_STAMP)
	$(RUN) triangulate $(PROJECT_DIR) --build $(BUILD_DIR)

$(CALIBRATE_ALL) &: $(TRIANGULATE_ALL) $(call settings,$(SETTINGS_calibrate)) $(CODE_calibrate) | $(VENV_STAMP)
	$(RUN) calibrate $(PROJECT_DIR) --build $(BUILD_DIR)

# the fit also reads a design meridian table, a CSV in the project folder
$(FIT_ALL) &: $(CALIBRATE_ALL) $(call settings,$(SETTINGS_fit)) $(CODE_fit) $(wildcard $(PROJECT_DIR)/*.csv) \
            | $(VENV_STAMP)
	$(RUN) fit $(PROJECT_DIR) --build $(BUILD_DIR)

# the earlier epoch is brought up to date first (its own make, in its own build folder); the comparison is
# rerun when its fit or calibration is newer
previous-epoch: | $(VENV_STAMP)
	$(if $(PREVIOUS),,$(error project.toml has no [monitoring] previous: nothing to compare with))
	@$(MAKE) --no-print-directory epoch PROJECT_DIR=$(PREV_DIR) BUILD_DIR=$(PREV_BUILD)

# the earlier epoch's history (its own comparison), where it has one, carries on into this one's
PREV_FILES := $(if $(PREVIOUS),$(PREV_BUILD)/fit/deviations.parquet $(PREV_BUILD)/calibrate/points.parquet \
              $(wildcard $(PREV_BUILD)/compare/history.parquet))
$(PREV_FILES): previous-epoch ; @:

# the earlier epoch's project.toml too: its [project] epoch is the comparison's start
$(COMPARE_ALL) &: $(CALIBRATE_ALL) $(FIT_ALL) $(call settings,$(SETTINGS_compare)) $(CODE_compare) $(PREV_FILES) \
                $(if $(PREVIOUS),$(wildcard $(PREV_DIR)/project.toml)) | previous-epoch
	$(RUN) compare $(PROJECT_DIR) --build $(BUILD_DIR)

# with [monitoring] previous, the report has the comparison (its figures and its section)
COMPARE_IF := $(if $(PREVIOUS),$(COMPARE_ALL))
$(ASSESS_ALL) &: $(FIT_ALL) $(CALIBRATE_ALL) $(COMPARE_IF) $(call settings,$(SETTINGS_assess)) $(CODE_assess) \
               | $(VENV_STAMP)
	$(RUN) assess $(PROJECT_DIR) --build $(BUILD_DIR)

# a survey measured from its photographs: the report shows what the measure stage found (and one photograph)
MEASURE_IF := $(if $(HAS_IMAGES),$(MEASURE_ALL))
$(RENDER_ALL) &: $(FIT_ALL) $(COMPARE_IF) $(MEASURE_IF) $(call settings,$(SETTINGS_render)) $(CODE_render) \
               | $(VENV_STAMP) $(SYSDEPS_STAMP)
	$(RUN) render $(PROJECT_DIR) --build $(BUILD_DIR)

$(REPORT_ALL) &: $(RENDER_ALL) $(ASSESS_ALL) $(COMPARE_IF) $(MEASURE_IF) $(ALL_SETTINGS) $(CODE_report) $(wildcard $(ROOT)/templates/*) \
               | $(VENV_STAMP) $(SYSDEPS_STAMP)
	$(RUN) report $(PROJECT_DIR) --build $(BUILD_DIR)

venv: $(VENV_STAMP) ## create .venv with the pinned packages

$(VENV_STAMP): $(ROOT)/requirements.txt
	$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "Python 3.11 or newer is needed"'
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --disable-pip-version-check -q -r $(ROOT)/requirements.txt
	touch $@

sysdeps: ## check (and with apt-get install) the system libraries of WeasyPrint and off-screen VTK
	$(ROOT)/tools/sysdeps.sh

$(SYSDEPS_STAMP): $(ROOT)/tools/sysdeps.sh | $(VENV_STAMP)
	$(ROOT)/tools/sysdeps.sh
	touch $@

# the suite on every core (pytest-xdist): each module, or each group of modules that share a build, on one
# worker, the longest groups first (tests/conftest.py, docs/testing.md); TEST_WORKERS=0 runs it in this process
TEST_WORKERS ?= auto
PYTEST := cd $(ROOT) && PYTHONPATH=$(ROOT) $(PY) -m pytest -q \
          -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder
test: | $(VENV_STAMP) $(SYSDEPS_STAMP) ## run the whole test suite (what CI runs)
	$(PYTEST) tests

test-fast: | $(VENV_STAMP) $(SYSDEPS_STAMP) ## the unit tests only, under a minute: the edit-test loop
	$(PYTEST) -m "not slow" tests

BENCH_STAMP := $(VENV)/.bench-requirements-stamp

$(BENCH_STAMP): $(ROOT)/requirements-bench.txt | $(VENV_STAMP)
	$(VENV)/bin/pip install --disable-pip-version-check -q -r $(ROOT)/requirements-bench.txt
	touch $@

bench: | $(VENV_STAMP) $(BENCH_STAMP) ## timing benchmarks, as ratios against baselines measured in the same run
	cd $(ROOT) && PYTHONPATH=$(ROOT) $(PY) -m bench

clean: ## remove build/ (keeps .venv)
	rm -rf $(ROOT)/build

endif  # FIRST_CALL
endif
