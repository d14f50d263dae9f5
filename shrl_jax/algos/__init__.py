"""The learning algorithms, one module each: its config, its pure update functions,
`make_train(loop, config, env, shield)` and `validate`, exported as `ALGORITHM` for
`shrl_jax.registry`. An algorithm imports only what lies below it (the loop, replay,
the safety layer, the shared on-policy pieces), never the registry or another
algorithm's trainer."""
