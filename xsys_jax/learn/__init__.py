"""The learned scheduler (docs/design.md section 4): RL building blocks, the policy, C-PPO (Algorithm 1),
the output rule, the variants and the training driver."""
