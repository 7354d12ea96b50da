# tower-inspect: scheduled runs over many towers. The Makefile's `reports` rule calls this file:
#
#   make reports SURVEYS=/surveys BUILD_ROOT=/out -j 2 [LOCK_WAIT=seconds] [FLEET_LAUNCH='srun -c 2 --mem=4G']
#
# Two levels (docs/operations.md):
#   1. `reports`: plan (python -m pipeline.fleet plan: find every project folder under SURVEYS, write a run
#      folder with surveys.mk), then this file again with RUN_DIR set, then the index (index.csv,
#      index.html); the exit status is the index step's: 0 only when every survey is ok.
#   2. `surveys`: one phony target per survey, listed in RUN_DIR/surveys.mk, where a later epoch's target
#      comes after its [monitoring] previous epoch's. Each runs `python -m pipeline.fleet job`: it takes the
#      survey's lock (waiting up to LOCK_WAIT s for another run), runs `make report` with its output in
#      BUILD_ROOT/logs/<survey>.log, records ok or failed, and exits 0, so that a failing survey does not
#      stop the others. The rules are recursive ('+'): Make's jobserver runs at most -j N surveys at once.
#      FLEET_LAUNCH is the prefix of each survey's make (a Slurm job under srun); the locks, the run folder
#      and the index stay on this machine.

ROOT := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))
SURVEYS ?= $(ROOT)/sample_projects
BUILD_ROOT ?= $(ROOT)/build
LOCK_WAIT ?= 14400
FLEET_LAUNCH ?=
export FLEET_LAUNCH
FLEET := PYTHONPATH=$(ROOT) $(ROOT)/.venv/bin/python -m pipeline.fleet

.PHONY: reports surveys
ifndef RUN_DIR
.DEFAULT_GOAL := reports

reports:
	+@run=$$($(FLEET) plan --surveys '$(SURVEYS)' --build-root '$(BUILD_ROOT)' --lock-wait '$(LOCK_WAIT)' --launch "$$FLEET_LAUNCH") || exit 2; \
	$(MAKE) --no-print-directory -f $(ROOT)/fleet.mk surveys RUN_DIR="$$run"; \
	$(FLEET) index --run "$$run"

else
.DEFAULT_GOAL := surveys
include $(RUN_DIR)/surveys.mk
.PHONY: $(SURVEY_JOBS)

surveys: $(SURVEY_JOBS)

$(SURVEY_JOBS):
	+@$(FLEET) job --run '$(RUN_DIR)' --make '$(MAKE)' '$@'

endif
