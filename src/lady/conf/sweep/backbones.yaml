# @package _global_
# Paper ablation: the temporal-fusion mixer (RWKV-7 against the other linear mixers and softmax).
#   python -m lady.train --multirun sweep=backbones
task_name: sweep_backbones
baseline: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      backbone: rwkv7,gla,mamba2,deltanet,transformer
