"""Job plumbing between a composed config and a finished run dir (``inmp.train`` and
``inmp.evaluate`` call it; lit/ holds only LightningModules and callbacks):

- ``run``: one training job (``run_job``), its trainer, the final report;
- ``config``: the config tree (``conf_dir``) and every check before work starts;
- ``teacher``: the INMP-T checkpoint a distilled student needs (reused or trained once);
- ``ddp``: the DDP strategy that keeps each job of a multirun on its own config;
- ``wandb_run`` / ``eval_logging``: the wandb identity and lifecycle of a job / evaluation;
- ``record``: the run record (``metrics.json``): one writer, one reader;
- ``guard``: what a failing job records and what it must never destroy;
- ``checkpoint``: reading a checkpoint back into its module, finding run / sweep dirs.
"""
