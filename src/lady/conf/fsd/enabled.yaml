# Feature state dropout (DRAMA): in training, fused camera+LiDAR tokens are dropped with p=0.1 and
# the ego-status token with p=0.5 (the "low rate for fusion" reading of DRAMA Table 2).
fused_dropout: 0.1
status_dropout: 0.5
