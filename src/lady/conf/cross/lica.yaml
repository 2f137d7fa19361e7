# Linear cross-attention (LICA): a mixer block encodes the queries, a second one runs over
# [context; encoded queries]; the last M tokens are kept. Uses the backbone's mixer.
name: lica
