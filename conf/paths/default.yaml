# The run directory is Hydra's; caches are shared between runs.
output_dir: ${hydra:runtime.output_dir}
cache_dir: ${oc.env:SPARSECRAFT_CACHE,${oc.env:HOME,.}/.cache/sparsecraft}
