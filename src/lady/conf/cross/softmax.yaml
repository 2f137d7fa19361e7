# Multi-head softmax cross-attention (the baseline LICA replaces).
name: softmax
