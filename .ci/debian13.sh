#!/usr/bin/env bash
# Run a command in the Debian 13 (trixie, dolfinx 0.9) root: see .ci/debian-root.sh.
#   usage: bash .ci/debian13.sh <command...>
exec bash "$(dirname "${BASH_SOURCE[0]}")/debian-root.sh" trixie "$@"
