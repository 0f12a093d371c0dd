#!/bin/sh
# Container entry point for the Kinemesh master image.
#   studio            the studio for a real rig: needs KINEMESH_RIG (a rig YAML, mounted) — or KINEMESH_SIM=N
#   batch ARGS...     `kinemesh batch` (e.g. as a Dask client)
#   worker ADDRESS    a Dask worker for a lab cluster (`dask worker ADDRESS`)
#   anything else     run as a command
set -eu
: "${KINEMESH_DATA_DIR:=/var/lib/kinemesh/data}"
: "${KINEMESH_PORT:=8600}"
mkdir -p "$KINEMESH_DATA_DIR"
cmd="${1:-studio}"
[ "$#" -gt 0 ] && shift
case "$cmd" in
  studio)
    if [ -n "${KINEMESH_RIG:-}" ]; then
      [ -r "$KINEMESH_RIG" ] || { echo "kinemesh: KINEMESH_RIG=$KINEMESH_RIG is not a readable file" >&2; exit 2; }
      exec kinemesh studio --host 0.0.0.0 --port "$KINEMESH_PORT" --data-dir "$KINEMESH_DATA_DIR" --config "$KINEMESH_RIG" "$@"
    fi
    exec kinemesh studio --host 0.0.0.0 --port "$KINEMESH_PORT" --data-dir "$KINEMESH_DATA_DIR" --sim "${KINEMESH_SIM:-4}" "$@"
    ;;
  batch)
    exec kinemesh batch "$@"
    ;;
  worker)
    [ "$#" -ge 1 ] || { echo "usage: worker SCHEDULER_ADDRESS [dask worker options]" >&2; exit 2; }
    exec dask worker --nthreads 1 "$@"
    ;;
  *)
    exec "$cmd" "$@"
    ;;
esac
