# The README's two commands: `make demo` and `make test`. Both set everything up first.
.PHONY: setup build test test-fast demo lint clean web

setup:
	@bash scripts/setup.sh

build: setup

test:
	@bash scripts/test.sh

# Unit tests only, for the edit loop; `make test` is the gate.
test-fast:
	@bash scripts/test_fast.sh

demo:
	@bash scripts/demo.sh $(ARGS)

# Rebuild the page `speech-hand view` serves (web/ -> src/speech_hand_cli/web/, committed).
web:
	@cd web && npm ci --no-audit --no-fund && npm run build

lint: setup
	@bash -c 'source env.sh && ruff check .'

clean:
	rm -rf build install log
