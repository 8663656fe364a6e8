#!/bin/bash
# A folder of videos as a Slurm job array on a shared cache: each array task is one shard of the
# batch (`--shard auto` reads SLURM_ARRAY_TASK_ID / _COUNT / _MIN), every video gets its own
# workspace under $OUT, and artifacts of identical inputs are built once for all tasks ($CACHE).
#
#   sbatch --array=0-7 examples/cluster/slurm-array.sh /shared/videos /shared/runs
#   # when the array is done (or as a dependent job: sbatch --dependency=afterany:<jobid> …):
#   d2rf batch-summary /shared/runs          # one table; names any shard that is missing
#
# A failed or preempted task is rerun as itself (sbatch --array=3 …): finished stages are reused
# from the cache and an interrupted training resumes from its last checkpoint.
# SGE (`qsub -t 1-8`) and LSF (`bsub -J "d2rf[1-8]"`) arrays work the same way with --shard auto.
#
#SBATCH --job-name=d2rf
#SBATCH --cpus-per-task=8
#SBATCH --mem=16G
#SBATCH --time=12:00:00
#SBATCH --output=d2rf-%A_%a.log
set -euo pipefail

VIDEOS=${1:?usage: sbatch --array=0-N slurm-array.sh VIDEOS_DIR OUT_DIR [d2rf batch flags…]}
OUT=${2:?usage: sbatch --array=0-N slurm-array.sh VIDEOS_DIR OUT_DIR [d2rf batch flags…]}
shift 2
CACHE=${D2RF_CACHE:-$OUT/.cache}
# One Python environment for the whole array, made once before the first task needs it
# (`d2rf doctor --install` on a login node); a shared D2RF_HOME avoids one install per node.
export D2RF_HOME=${D2RF_HOME:-$OUT/.d2rf-home}

exec d2rf pipeline batch "$VIDEOS" --out "$OUT" --cache "$CACHE" --shard auto --jobs 1 "$@"
