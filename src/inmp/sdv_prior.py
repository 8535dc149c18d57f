"""``python -m inmp.sdv_prior RUN_DIR [sdv_prior.key=value ...]``: the ``sdv_prior`` stage
(``inmp.jobs.sdv_prior``) on a finished run dir."""

from inmp.jobs.sdv_prior import main

if __name__ == "__main__":
    main()
