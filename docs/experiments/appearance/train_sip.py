"""kdil-dense with more same-instance pairs (two cameras of one scene): the shipped config with
same_instance_prob 0.5 instead of 0.15 (docs/appearance.md, section 5g). 34 min of training here.

usage: MUJOCO_GL=egl python train_sip.py    (writes /work/bench/sip/w_sip05.pt)
"""
from pathlib import Path
from kdil_studio.sim.feature_train import TrainConfig, train
rec = train(Path("/work/bench/sip/w_sip05.pt"), config=TrainConfig(same_instance_prob=0.5), progress=lambda s: print(s, flush=True))
print(rec.get("validation"), rec.get("seconds"), rec.get("hash"))
