"""Copy a training run with its latest checkpoint's optimizer state zeroed (evaluation reads only the
parameters), so the run directory compresses to about the size of its parameters for shipping."""
import os, shutil, sys
import jax, jax.numpy as jnp
import orbax.checkpoint as ocp
from anybimanual_jax.training import train

src, dst = sys.argv[1:3]
config = train.read_config(src)
with train.checkpoint_manager(src, keep=None, create=False) as m:
  step = m.latest_step()
  abstract = train._abstract_state(config, train._dummy_buffer(config), train.make_mesh(1))
  state = train.restore_state(m, step, abstract, src)
state = state.replace(opt_state=jax.tree_util.tree_map(jnp.zeros_like, state.opt_state))
os.makedirs(dst, exist_ok=True)
for name in os.listdir(src):
  if name != train.CHECKPOINT_DIR and os.path.isfile(os.path.join(src, name)):
    shutil.copy2(os.path.join(src, name), dst)
with train.checkpoint_manager(dst, keep=1) as m:
  m.save(step, args=ocp.args.StandardSave(state))
_, p0 = train.load_checkpoint(src)
_, p1 = train.load_checkpoint(dst)
same = all(bool(jnp.array_equal(a, b)) for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(p1)))
print(f"stripped {src} step {step} -> {dst}; parameters equal: {same}")
assert same
