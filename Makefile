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

# The main job: simulate small rust and car-paint footage, process each into a layered package
# (all stages, the Principled fit among them), measure it against the simulator's ground truth
# (at the dome's directions and at unmeasured ones), and render it on a sphere under bpy's
# city HDRI and the key light at every measured age and between them (Cycles), linear and
# warped interpolation side by side, with contact sheets; everything lands in $(DEMO)/.
demo: $(STAMP)
	mkdir -p $(DEMO)
	for m in rust carpaint; do \
	  $(BIN)/tvbtf simulate $(DEMO)/$$m-footage --material $$m --dome tiny --resolution 32 --exposures 2 --overwrite || exit 1; \
	  $(BIN)/tvbtf process $(DEMO)/$$m-footage $(DEMO)/$$m.tvbtf --resolution 32 --components 16 --analytic --overwrite || exit 1; \
	  $(BIN)/tvbtf eval $(DEMO)/$$m.tvbtf --reference $(DEMO)/$$m-footage --plots $(DEMO)/$$m-plots --json > $(DEMO)/$$m-eval.json || exit 1; \
	  $(BIN)/tvbtf eval $(DEMO)/$$m.tvbtf --holdout 2 --json > $(DEMO)/$$m-holdout.json || exit 1; \
	  $(BIN)/tvbtf eval $(DEMO)/$$m.tvbtf --reference $(DEMO)/$$m-footage --novel 200 --json > $(DEMO)/$$m-novel.json || exit 1; \
	  $(BIN)/tvbtf render $(DEMO)/$$m.tvbtf $(DEMO)/$$m-sphere --scene sphere --between 1 --interpolation both --samples 8 \
	    --resolution 192x192 --components 12 --hdri city --world 1 --json > $(DEMO)/$$m-render.json || exit 1; \
	done
	$(BIN)/tvbtf montage $(DEMO)/rust-footage $(DEMO)/rust-footage-across-ages.png --camera 3 --light 8
	$(BIN)/python tools/stack_sheets.py $(DEMO)/contact_sheet.png $(DEMO)/rust-sphere/contact_sheet.png $(DEMO)/carpaint-sphere/contact_sheet.png
	$(BIN)/tvbtf info $(DEMO)/rust.tvbtf
	$(BIN)/tvbtf export-btf $(DEMO)/rust.tvbtf $(DEMO)/rust-step2.btf --step 2 --overwrite
	@echo "demo output in $(DEMO)/ (contact_sheet.png: both materials across their ages)"

# The whole test suite (two pytest-xdist workers: the Blender renders beside the rest, see
# tests/conftest.py), then the Blender extension validated and zipped.
test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadgroup --no-loadscope-reorder
	$(BIN)/python tools/build_extension.py

extension: $(STAMP)
	$(BIN)/python tools/build_extension.py

bench: $(STAMP)
	for b in bench/*.py; do $(BIN)/python $$b --quick || exit 1; done

clean:
	rm -rf $(VENV) build out .pytest_cache
