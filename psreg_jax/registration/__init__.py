"""Registering clouds: the front door and everything behind it.

    api.py          register(source, target), the Registrar, Registration
    functional.py   load_model / prepare_batch / registration_fn: the model as (config, variables) for JAX code
    inference.py    the jitted registration function, its validated entry, the prior-guided passes
    selection.py    which estimate a registration returns (prior.select, the pose search's choice)
    pose_search.py  seeds for clouds in any pose (FPFH + RANSAC, the prior model over turned sources)
    confidence.py   fitness, margin and confidence of an estimate, from the clouds alone
    input_setup.py  the model, unit and voxel chosen from the clouds
    shipped.py      the models shipped with the package, by name
    routing.py      which expert each superpoint goes to (plots)

`psreg_jax.register`, `psreg_jax.Registrar`, ... are the public names; importing this package is cheap.
"""
