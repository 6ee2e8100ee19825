"""LeRobot v3.0 datasets in and out: `layout` (the format), `mapping` (which features are ours),
`export` (a built dataset -> LeRobot), `import_` (LeRobot -> a built dataset); the CLI is
`python -m vla_jax.data.lerobot` (docs/DATA.md section 5)."""
