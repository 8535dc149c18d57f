# Every artefact goes under the Hydra output dir; shared caches under cache_dir.
root_dir: ${hydra:runtime.cwd}
# relative defaults: hydra.sweep.dir is resolved before hydra:runtime.cwd exists; the runner
# makes them absolute once the job starts
output_root: ${oc.env:INMP_OUTPUT_ROOT,outputs}
cache_dir: ${oc.env:INMP_CACHE_DIR,.cache/inmp}
teachers_dir: ${paths.output_root}/teachers
output_dir: ${hydra:runtime.output_dir}
