#!/bin/bash
# Usage: bash benchmarks/inertial3d_run.sh  (in an empty folder; writes log_*, est, m.json there).
# Times the command a user types, `roboloc run LOG --out EST` (no flags but the filter), on the
# two shipped 3-D examples (seed 1), with the default backend (auto: the compiled Gaussian
# backend) and with --backend reference; the first auto run of a fresh checkout compiles.
EX="$(cd "$(dirname "$0")"/../examples && pwd)"
for ex in two_floor paper_lab_two_heights; do
  roboloc simulate "$EX/$ex.toml" --out log_$ex --seed 1 >/dev/null 2>&1
  for f in ekf ukf; do
    for be in auto reference; do
      for rep in 1 2 3; do
        rm -rf est
        s=$(date +%s.%N)
        roboloc run log_$ex --out est --filter $f --backend $be > out.txt 2>&1
        e=$(date +%s.%N)
        loop=$(grep -o "epochs in [0-9.]* s" out.txt | head -1)
        echo "$ex $f $be rep$rep wall $(echo "$e - $s" | bc) ($loop)"
      done
    done
    rm -rf est; roboloc run log_$ex --out est --filter $f >/dev/null 2>&1
    s=$(date +%s.%N); roboloc evaluate est --truth log_$ex --out m.json > ev.txt 2>&1; e=$(date +%s.%N)
    echo "$ex $f evaluate wall $(echo "$e - $s" | bc)"
  done
done
