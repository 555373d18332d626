"""Scratch (not committed): PerAct2 paper train-step timing on GPU."""
import sys, time
import jax, jax.numpy as jnp, optax
from anybimanual_jax.models import config as C, peract, peract2
from anybimanual_jax.training import losses

def run(batch, dtype, impl, mask, n=10, upsample="transpose"):
    cfg = C.PerActConfig.paper(dtype=dtype, attention_impl=impl, upsample=upsample, mask_lang_padding=mask)
    model = peract2.PerAct2(cfg)
    obs = C.example_observation(cfg, batch, 2)
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    tgt = C.Action(jax.random.randint(k[0], (2, batch, 3), 0, 100), jax.random.randint(k[1], (2, batch, 3), 0, 72),
                   jax.random.randint(k[2], (2, batch), 0, 2), jax.random.randint(k[3], (2, batch), 0, 2))
    params = jax.jit(model.init)(jax.random.PRNGKey(0), obs)["params"]
    opt = optax.adam(1e-4)
    state = opt.init(params)
    def loss_fn(p, rng, obs, tgt):
        out = model.apply({"params": p}, obs, deterministic=False, rngs={"dropout": rng})
        return losses.bimanual_losses(out, tgt)[0]
    def step(p, s, rng, obs, tgt):
        l, g = jax.value_and_grad(loss_fn)(p, rng, obs, tgt)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, l
    step = jax.jit(step, donate_argnums=(0, 1))
    t = time.time(); params, state, l = step(params, state, jax.random.PRNGKey(0), obs, tgt); l.block_until_ready(); tc = time.time() - t
    t = time.time()
    for i in range(n):
        params, state, l = step(params, state, jax.random.PRNGKey(i), obs, tgt)
    l.block_until_ready()
    dt = (time.time() - t) / n
    st = jax.devices()[0].memory_stats() or {}
    print(f"batch {batch} {jnp.dtype(dtype).name} impl={impl} mask={mask} up={upsample}: {dt*1000:.1f} ms/step, compile {tc:.1f}s, loss {float(l):.2f}, peak {st.get('peak_bytes_in_use',0)/2**30:.1f} GiB", flush=True)

for spec in sys.argv[1:]:
    b, d, i, m = spec.split(",")
    try:
        run(int(b), {"bf16": jnp.bfloat16, "f32": jnp.float32}[d], None if i == "none" else i, m == "mask")
    except Exception as e:
        print("FAILED", spec, type(e).__name__, str(e)[:500], flush=True)
