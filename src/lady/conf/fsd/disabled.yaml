# No feature state dropout.
fused_dropout: 0.0
status_dropout: 0.0
