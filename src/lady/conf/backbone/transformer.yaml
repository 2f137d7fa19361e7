# Sequence mixer of the temporal fusion (and of LICA): lady.mixers.build_mixer("transformer", ...).
name: transformer
