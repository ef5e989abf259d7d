#!/usr/bin/env bash
# Run a command in a Debian unstable (sid) root, whose dolfinx is the newest Debian
# packages (0.11 in December 2026): see .ci/debian-root.sh.
#   usage: bash .ci/debian-sid.sh <command...>
exec bash "$(dirname "${BASH_SOURCE[0]}")/debian-root.sh" sid "$@"
