# Sourced by the experiment scripts under results/ (bash): `arm NAME [TRAIN ARGS...]` trains one arm of an
# experiment, `$qpa train "${base[@]}" TRAIN ARGS... --out $out/NAME`, its output in $out/NAME/log.txt and its
# wall-clock in $out/NAME/time.txt. A finished arm ($out/NAME/done) is skipped; an unfinished one starts again
# from nothing. The caller sets `qpa` (the binary), `out` (the experiment's output folder) and `base` (the
# arguments every run of the arm shares).
arm() {
  local name=$1; shift
  [ -f "$out/$name/done" ] && return 0
  rm -rf "${out:?}/$name" && mkdir -p "$out/$name"
  /usr/bin/time -f "%e s" -o "$out/$name/time.txt" "$qpa" train "${base[@]}" "$@" --out "$out/$name" > "$out/$name/log.txt" 2>&1
  touch "$out/$name/done"
}
