"""The ``sfcrp`` commands: argument parsing and printing only, one module per command or command
group. Each module defines ``register(subparsers)``, adding its sub-commands with
``set_defaults(func=...)``; ``func(args)`` returns an exit code and calls the library
(``sfcrp_jax.flow_train.train_flow``, ``sfcrp_jax.main_job.run_main``, ...). A module imports
what its command needs inside the functions, so registering a command imports no jax
(``sfcrp_jax.cli`` lists the modules)."""
