# The two entry points of the project (see README.md). Each sets up .venv itself.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO := out/demo

.PHONY: demo test bench extension clean

$(STAMP): pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet -r requirements.lock
	$(BIN)/pip install --quiet --no-deps -e .
	touch $(STAMP)

# The main job: build a package, inspect it, decode views at several ages, export to Bonn .btf.
demo: $(STAMP)
	mkdir -p $(DEMO)
	$(BIN)/tvbtf simulate $(DEMO)/footage --material rust --dome tiny --resolution 16 --steps 3 --overwrite
	$(BIN)/tvbtf calibrate $(DEMO)/footage --json > $(DEMO)/calibration-summary.json
	$(BIN)/tvbtf register $(DEMO)/footage --resolution 16
	rm -rf $(DEMO)/rectified
	$(BIN)/tvbtf rectify $(DEMO)/footage $(DEMO)/rectified --resolution 16 --json > $(DEMO)/rectify-summary.json
	$(BIN)/tvbtf montage $(DEMO)/footage $(DEMO)/footage-across-ages.png --camera 3 --light 8 --rectified $(DEMO)/rectified
	$(BIN)/tvbtf process $(DEMO)/footage $(DEMO)/rust-from-footage.tvbtf --resolution 16 --components 32 --overwrite
	$(BIN)/tvbtf eval $(DEMO)/rust-from-footage.tvbtf --reference $(DEMO)/footage --plots $(DEMO)/plots --json > $(DEMO)/eval.json
	$(BIN)/tvbtf synth $(DEMO)/rust.tvbtf --material rust --resolution 64 --components 16 --dome full --overwrite
	$(BIN)/tvbtf info $(DEMO)/rust.tvbtf
	$(BIN)/tvbtf info $(DEMO)/rust.tvbtf --json > $(DEMO)/info.json
	for age in 0 10 25 40 70; do \
	  $(BIN)/tvbtf decode $(DEMO)/rust.tvbtf --view 30,90 --light 45,0 --age $$age \
	    --out $(DEMO)/age-$$age.png --overwrite || exit 1; \
	done
	$(BIN)/tvbtf export-btf $(DEMO)/rust.tvbtf $(DEMO)/rust-step2.btf --step 2 --overwrite
	@echo "demo output in $(DEMO)/"

# The whole test suite, then the Blender extension validated and zipped.
test: $(STAMP)
	$(BIN)/python -m pytest
	$(BIN)/python tools/build_extension.py

extension: $(STAMP)
	$(BIN)/python tools/build_extension.py

bench: $(STAMP)
	for b in bench/*.py; do $(BIN)/python $$b --quick || exit 1; done

clean:
	rm -rf $(VENV) build out .pytest_cache
