"""MuJoCo MJX versions of three Bullet-Safety-Gym tasks (placeholder until the envs land)."""
