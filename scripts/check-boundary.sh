#!/usr/bin/env bash
# The boundary of docs/architecture.md, checked from outside the code: the pure core crate
# (`core/`, driftcast-core) builds on its own, without its optional OpenAPI derives, and none of
# the edge's crates (HTTP, async, SQL, command line, metrics) is among its dependencies.
# The edge's own layering is checked by `tests/architecture.rs`.
set -euo pipefail
cd "$(dirname "$0")/.."

forbidden='^(axum|axum-core|tokio|hyper|hyper-util|tower|tower-http|clap|clap_builder|rusqlite|reqwest|utoipa|tungstenite|tokio-tungstenite|metrics|tracing)$'
deps=$(cargo tree --locked -p driftcast-core --no-default-features -e normal --prefix none | awk '{print $1}' | sort -u)
if bad=$(grep -E "$forbidden" <<<"$deps"); then
    echo "driftcast-core depends on edge crates:" >&2
    echo "$bad" >&2
    exit 1
fi
echo "driftcast-core depends on $(wc -l <<<"$deps") crates, none of them an edge crate"

cargo check --locked -p driftcast-core --no-default-features --all-targets
echo "driftcast-core builds and its tests compile without the openapi feature"
