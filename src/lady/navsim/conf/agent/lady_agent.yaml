# LADY as a NAVSIM agent (lady.navsim.LadyAgent), for NAVSIM's run_pdm_score.py / run_training.py /
# run_create_submission_pickle.py. Add this package's config folder to NAVSIM's search path:
#   python $NAVSIM_DEVKIT_ROOT/navsim/planning/script/run_pdm_score.py agent=lady_agent \
#     agent.checkpoint_path=/path/to/last.ckpt \
#     'hydra.searchpath=[pkg://navsim.planning.script.config.common,pkg://lady.navsim.conf]' ...
_target_: lady.navsim.agent.LadyAgent
_convert_: 'all'

checkpoint_path: ???
# Frames fed per scene (null: the model's training history), capped by the scene filter's 4.
history_frames: null
num_history_frames: 4
seed: 0
device: cpu
# NAVSIM-side training (run_training.py): the paper's Adam + ReduceLROnPlateau on val/loss.
lr: 1e-4
lr_patience: 10
lr_factor: 0.5
