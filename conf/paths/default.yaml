# Every artefact goes under the Hydra output dir; shared caches under cache_dir.
root_dir: ${hydra:runtime.cwd}
output_root: ${oc.env:INMP_OUTPUT_ROOT,${paths.root_dir}/outputs}
cache_dir: ${oc.env:INMP_CACHE_DIR,${paths.root_dir}/.cache/inmp}
teachers_dir: ${paths.output_root}/teachers
output_dir: ${hydra:runtime.output_dir}
