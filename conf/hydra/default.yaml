# One folder per distinct command: re-running the same command resumes in the same folder.
run:
  dir: outputs/${name}/${sc_run_id:${hydra:job.override_dirname}}
sweep:
  dir: multirun/${name}/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra:job.num}_${sc_run_id:${hydra:job.override_dirname}}
job:
  chdir: false
  config:
    override_dirname:
      exclude_keys: [experiment, resume, fit, test, export_mesh, hydra.verbose, trainer, logger, evaluation.dtu_eval_dir, evaluation.ray_backend, evaluation.face_test]
# The run folder is made before Hydra writes there, so that one that cannot be written is one line.
callbacks:
  run_folder:
    _target_: sparsecraft.config.RunFolderCheck
