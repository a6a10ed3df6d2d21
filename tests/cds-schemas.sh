#!/usr/bin/env bash
# Checks the CDS Hooks bodies the test suite produced (tests/cds.rs keeps each one under
# target/cds-bodies/<schema>/) against the project's CDS Hooks 2.0.1 JSON Schemas with
# check-jsonschema (PyPI), a validator written by others. Run after `cargo test`; fails when a
# body breaks its schema or when the suite kept no bodies.
set -euo pipefail
cd "$(dirname "$0")/.."
version=0.39.0
venv="${CHECK_JSONSCHEMA_VENV:-target/check-jsonschema-venv}"
if [ ! -x "$venv/bin/check-jsonschema" ] || ! "$venv/bin/check-jsonschema" --version 2>/dev/null | grep -q "$version"; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet "check-jsonschema==$version"
fi
status=0
for name in discovery request response feedback; do
  files=(target/cds-bodies/"$name"/*.json)
  if [ ! -e "${files[0]}" ]; then echo "no $name bodies kept by the tests"; status=1; continue; fi
  echo "== ${#files[@]} $name bodies against schemas/cds-hooks-2.0.1/$name.schema.json"
  "$venv/bin/check-jsonschema" --schemafile "schemas/cds-hooks-2.0.1/$name.schema.json" "${files[@]}" || status=1
done
exit $status
