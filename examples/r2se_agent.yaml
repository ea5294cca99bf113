# The agent config of `r2se carla check` and of Bench2Drive's evaluator (--agent-config).
# Copy it and point `run` at your finished r2se run (paths are relative to where you start the command).
run: runs/default-s0        # a finished r2se run ...
planner: r2se               # ... and which of its planners: generalist, r2se, r2se_online, ft_margin, pick, ego_mlp
# checkpoint: runs/default-s0/pretrain/generalist/model.safetensors   # instead of run + planner
sensor_seed: 0
