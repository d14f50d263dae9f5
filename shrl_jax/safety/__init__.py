"""The safety layer, lowest module first: `projection` (the exact QP of paper eq. 3),
`cost_model` (the linear cost model of eq. 2, its config and network), `cost_data`,
`cost_cache` and `cost_training` (collecting, caching and fitting it), and `shield` (the
layer between a policy and the env that every `safe_*` algorithm uses)."""
