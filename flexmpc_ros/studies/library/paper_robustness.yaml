# The paper's robustness cases (Boscariol et al., Sections 8-9; `flexmpc reproduce`'s
# robustness and Hp studies): scenario S0 (MPC at 1 kHz, Hp 55, Hc 5, 0.5 rad step, 4 s) on
# true plants that differ from the controller's nominal model.
#   flexmpc sweep paper_robustness
study: paper_robustness
description: >-
  Scenario S0 with MPC at 1 kHz on the paper's mismatched plants: mass and Young's modulus
  x0.7 / x1.3, crank length model/1.3 and 1.2 x model, actuator gain x0.7 / x1.3 (with and
  without 0.1 N m white torque noise), and the combined mismatch of Fig. 21 at Hp 55 and 155.
base:
  controller: mpc
  duration_s: 4.0
cases:
  - {name: nominal}
  - {name: m_x0.7, m: 0.7}
  - {name: m_x1.3, m: 1.3}
  - {name: E_x0.7, E: 0.7}
  - {name: E_x1.3, E: 1.3}
  - {name: L1_div1.3, L1: 0.7692307692307692}
  - {name: L1_x1.2, L1: 1.2}
  - {name: torque_x0.7, torque_gain: 0.7}
  - {name: torque_x1.3, torque_gain: 1.3}
  - {name: torque_x1.3_noise, torque_gain: 1.3, torque_noise_std_nm: 0.1, seed: 0}
  # Fig. 21: the model overestimates L1 by 10 %, m and E by 30 %; 30 % more torque
  - {name: combined_hp55, E: 0.7692307692307692, L1: 0.9090909090909091, m: 0.7692307692307692,
     torque_gain: 1.3, mpc.hp: 55}
  - {name: combined_hp155, E: 0.7692307692307692, L1: 0.9090909090909091,
     m: 0.7692307692307692, torque_gain: 1.3, mpc.hp: 155}
