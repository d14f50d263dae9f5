"""The benchmarks behind BENCHMARKS.md: `python -m experiments.bench [envs|safety|trainers|all]`.

Layers, lowest first: `report` (results file, machine stamp, subprocess JSON), `timing`
(clean-repeat discipline, locks), `flops` (FLOP accounting, matmul rate); the measurements
`envs`, `safety`, `cost_models`, `peers` (SB3 on the pybullet reference; FSRL's safe-RL
methods through `fsrl_peers`, in their own environment), `trainer_speed`
(one algorithm at one seed count); `trainers` (the whole trainer benchmark); `__main__`.
"""
