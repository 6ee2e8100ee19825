import sys, time, os
import jax, jax.numpy as jnp, numpy as np, dataclasses
from vla_jax.models import vla, sizes
from vla_jax.models.trainable import trainable_mask
from vla_jax.train.step import DataParallel, make_train_step
from vla_jax.train.state import create_train_state
from vla_jax.train.optimizer import build_optimizer
from vla_jax.train.config import OptimizerConfig
def bench(size, B, N, K, A=10, steps=5):
    base = sizes.get_config(size)
    cfg = dataclasses.replace(base, chunk=K, action_dim=A, lora=dataclasses.replace(base.lora, rank=0), film=False)
    batch = vla.example_batch(cfg, B, N, 16)
    batch["target"] = np.zeros((B,K,A),np.float32)
    t=time.time(); params = vla.init(jax.random.PRNGKey(0), cfg); jax.block_until_ready(params); ti=time.time()-t
    def loss_fn(p, b, rng):
        out,_ = vla.apply(p, b, cfg, train=True, hand_head=True)
        return jnp.mean(jnp.abs(out["actions"]-b["target"])) + jnp.mean(out["hand_keypoints"]**2), {}
    opt = build_optimizer(OptimizerConfig(), 100)
    par = DataParallel()
    st = par.replicate(create_train_state(params, trainable_mask(params, train_base=True), opt, jax.random.PRNGKey(1), "float32"))
    step = make_train_step(loss_fn, opt, par)
    t=time.time(); st,m = step(st, par.shard_batch(batch)); jax.block_until_ready(m); tc=time.time()-t
    t=time.time()
    for i in range(steps): st,m = step(st, par.shard_batch(batch)); jax.block_until_ready(m)
    print(f"{size} B={B} N={N} K={K}: init {ti:.1f}s compile+1 {tc:.1f}s step {(time.time()-t)/steps:.3f}s", flush=True)
for spec in sys.argv[1:]:
    s,B,N,K = spec.split(":"); bench(s,int(B),int(N),int(K))
