# Sequence mixer of the temporal fusion (and of LICA): lady.mixers.build_mixer("rwkv7", ...).
name: rwkv7
