#!/usr/bin/env bash
# A grid that outlives a session (benchmarks/measured/in_progress/README.md): a session's checkout is fresh, so
# the ignored results/ is empty at its start; the grid's resumable store is committed under
# benchmarks/measured/in_progress/NAME/ (episodes.jsonl, run.json, args: the `obact eval` options after the
# method, one line) and continued by the next session.
#   bash benchmarks/in_progress.sh resume NAME [SHARDS]  copy the committed store into results/in_progress/NAME/s<i>
#                                                        (one copy a shard; default 2, what fills this 2-core CPU)
#                                                        and the committed slim plans into its view cache
#                                                        (results/in_progress/NAME/views; no entry there is replaced),
#                                                        and start the shards in the background (nice 19, their own
#                                                        scheduler group at nice 19 too, so they yield to the shell)
#   bash benchmarks/in_progress.sh save NAME             merge the shards' stores (each line once) into the committed
#                                                        folder, add the new AV plans to its views/ as slim entries
#                                                        (plan_cache.export_slim, ~5 KB a scene) and rebuild its
#                                                        interim table (--report); commit it
#   bash benchmarks/in_progress.sh stop NAME             stop the shards (a batch in flight is rerun on resume)
set -euo pipefail
MODE=${1:?resume, save or stop}
NAME=${2:?NAME: a folder of benchmarks/measured/in_progress}
cd "$(dirname "$0")/.."
KEPT=benchmarks/measured/in_progress/$NAME
WORK=results/in_progress/$NAME
OBACT=${OBACT:-.venv/bin/obact}
PY=${PY:-.venv/bin/python}
[ -f "$KEPT/args" ] || { echo "$KEPT/args is missing (the obact eval options of the grid, one line)"; exit 2; }
read -r -a ARGS < "$KEPT/args"
pids() { pgrep -f -- "--out $WORK/s" || true; }

case "$MODE" in
  resume)
    n=${3:-2}
    [ -z "$(pids)" ] || { echo "shards of $NAME are running already: $(pids | tr '\n' ' ')"; exit 2; }
    # the plans of earlier sessions (slim: each renders its test image again, checked by its digest)
    if [ -d "$KEPT/views" ]; then mkdir -p "$WORK/views" && cp -rn "$KEPT/views/." "$WORK/views/"; fi
    for i in $(seq 0 $((n - 1))); do
      d=$WORK/s$i
      mkdir -p "$d"
      # a shard's own store is the newest copy of its lines; the committed one adds the other shards' lines (a
      # grid just begun has neither: its shards start empty and write their own run.json)
      if [ ! -f "$d/episodes.jsonl" ] && [ -f "$KEPT/episodes.jsonl" ]; then cp "$KEPT/episodes.jsonl" "$d/"; fi
      if [ -f "$KEPT/run.json" ]; then cp "$KEPT/run.json" "$d/"; fi
      setsid nohup nice -n 19 "$OBACT" eval "${ARGS[@]}" --shard "$i/$n" --no-progress --out "$d" \
        >> "$d.log" 2>&1 < /dev/null &
      echo "shard $i/$n: pid $!, log $d.log"
    done
    sleep 2
    # each setsid job is a scheduler group of its own, where nice alone does not reach across groups
    for p in $(pids); do echo 19 > "/proc/$p/autogroup" 2>/dev/null || true; done
    ;;
  save)
    shopt -s nullglob
    stores=("$WORK"/s*/episodes.jsonl)
    [ ${#stores[@]} -gt 0 ] || { echo "no shard store under $WORK"; exit 2; }
    tmp=$(mktemp)
    # the committed lines first, then each shard's: the shards began as copies, so their shared lines are the
    # same bytes and awk keeps one of each
    base=$KEPT/episodes.jsonl
    [ -f "$base" ] || base=/dev/null
    cat "$base" "${stores[@]}" | awk '!seen[$0]++' > "$tmp"
    mv "$tmp" "$KEPT/episodes.jsonl"
    [ -f "$KEPT/run.json" ] || cp "$(dirname "${stores[0]}")/run.json" "$KEPT/"
    chmod 644 "$KEPT/episodes.jsonl"
    if [ -d "$WORK/views" ]; then
      "$PY" -c "import sys; from obact_jax.evaluate.plan_cache import export_slim; print('views:', export_slim(*sys.argv[1:]))" \
        "$WORK/views" "$KEPT/views"
    fi
    "$OBACT" eval "${ARGS[@]}" --out "$KEPT" --report --no-progress | tail -n 1
    echo "$(wc -l < "$KEPT/episodes.jsonl") lines in $KEPT/episodes.jsonl: commit $KEPT"
    ;;
  stop)
    p=$(pids)
    [ -n "$p" ] && kill $p && echo "stopped $(echo $p | wc -w) shard(s)" || echo "no shard of $NAME is running"
    ;;
  *) echo "mode must be resume, save or stop"; exit 2 ;;
esac
