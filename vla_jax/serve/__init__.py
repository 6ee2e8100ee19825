"""Model host server, robot-interface client and their wire protocol.

Importing this package must stay free of JAX: the robot computer imports
`vla_jax.serve.client` and `vla_jax.serve.protocol` with only numpy, websockets and msgpack.
"""
