# L^T = lambda_o L_O + lambda_p L_P;  L^S adds lambda_d (lambda_do L_DO + lambda_dp L_DP + lambda_df L_DF)
# (paper §3.4-3.5). do / dp / df switch the distillation terms (student only).
# Every key is a field of inmp.losses.config.LossConfig; the schema rejects a misspelt or missing one.
defaults:
  - _schema
  - _self_
lambda_o: 1.0
lambda_p: 1.0
lambda_d: 1.0
do: true
dp: true
df: true
lambda_do: 1.0
lambda_dp: 1.0
lambda_df: 1.0
# L_P targets: hard (the paper's: the GT candidate, U(tau_hat) excluded) | soft (distance-aware
# softmax(-D(tau, tau_hat) / p_temperature) over all candidates, teaches ranking the sampled ones)
p_target: soft
p_temperature: 0.5       # [m] (1.0: the SDV target spreads over ~18 of 64 candidates)
# the SDV's node term of L_P counts as this many actors' (1: the paper's plain mean over up to
# 1 + N = 9 nodes, so the plan gets a ninth of the node loss; inmp.losses.planning)
p_ego_weight: 1.0
# L_DEPTH (beyond the paper, BEVDepth): cross-entropy of the t0 lift's depth distribution
# against the depth where each camera ray first hits the ground or a GT box (0 switches it off).
# INMP-S-ND, 300 steps, seed 0, 48 val windows: vehicle AP@2m 0.028 -> 0.101 (lambda 1), 0.079
# (lambda 3); AP@4m 0.145 -> 0.207 / 0.191.
lambda_depth: 1.0
# L_OCC (beyond the paper, FIERY): dense BEV occupancy + velocity on every cell a GT agent
# covers (inmp.losses.occupancy); needs model.occupancy_hidden > 0. 0 switches it off.
lambda_occ: 0.0
# State noise on the teacher-forced actor nodes (inmp.model.node_noise, beyond the paper): stds
# [lon m, lat m, yaw rad, speed m/s] in each node's heading frame, each actor noised with
# probability node_noise_prob; the GT future stays the target. [0, 0, 0, 0]: the GT state, as
# the paper. Fitted to main job U's matched vehicle detections ([0.9, 0.2, 0.04, 1.2], prob
# 0.5) with model.unary.node_feature=true, the teacher (500 steps, whole val split, 361 windows)
# against U's: matched prediction mode 6.59 -> 7.87 m, mean 5.55 -> 5.52 m; GT actors mode
# 2.86 -> 4.66 m; plan L2 @4 s 6.03 -> 6.57 m: the marginals flatten, so off (docs/results.md)
node_noise: [0.0, 0.0, 0.0, 0.0]
node_noise_prob: 0.0
# detection details
# L_OC: focal (RetinaNet, every anchor) | hard_negative (SSD mining, neg_pos_ratio negatives per
# positive). With mining the easy background is never in the loss and drifts: after the 700-step
# main job every anchor scored 0.24-0.28 (54 phantoms per closed-loop replan at score_thresh 0.2).
# INMP-S-ND, 300 steps, seed 0, 48 val windows: vehicle AP@2m 0.085 -> 0.184 (focal), AP@1m
# 0.004 -> 0.027, plan L2@4s 19.9 -> 15.0 m
cls_loss: focal
focal_gamma: 2.0
focal_alpha: 0.25
neg_pos_ratio: 3.0       # hard-negative mining ratio for L_OC
distill_temperature: 1.0 # L_DOC soft labels
