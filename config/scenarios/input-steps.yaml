# Many input changes for measuring the input delay d_I (docs/performance.md).
# Every change is on the 10 ms tick grid (a scripted change off the grid applies at its
# nearest tick, see athena_hil/scenario.py, so d_I against the script would be shifted
# by up to half a tick); changes come every 0.23 s, so they fall at every phase of the
# paper's 100 ms input period.  Each axis goes out and back: the tip stays near X0.
name: input-steps
description: "86 deflection changes every 0.23 s (x, y, z out and back at v1 and v2), for the input delay"
duration_s: 20.0
initial_tip_mm: [200.0, 150.0, -100.0]
events:
  - {time_s: 0.23, deflection: [0.3, 0.0, 0.0]}
  - {time_s: 0.46, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 0.69, deflection: [-0.3, 0.0, 0.0]}
  - {time_s: 0.92, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 1.15, deflection: [0.8, 0.0, 0.0]}
  - {time_s: 1.38, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 1.61, deflection: [-0.8, 0.0, 0.0]}
  - {time_s: 1.84, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 2.07, deflection: [0.0, 0.3, 0.0]}
  - {time_s: 2.30, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 2.53, deflection: [0.0, -0.3, 0.0]}
  - {time_s: 2.76, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 2.99, deflection: [0.0, 0.8, 0.0]}
  - {time_s: 3.22, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 3.45, deflection: [0.0, -0.8, 0.0]}
  - {time_s: 3.68, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 3.91, deflection: [0.0, 0.0, 0.3]}
  - {time_s: 4.14, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 4.37, deflection: [0.0, 0.0, -0.3]}
  - {time_s: 4.60, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 4.83, deflection: [0.0, 0.0, 0.8]}
  - {time_s: 5.06, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 5.29, deflection: [0.0, 0.0, -0.8]}
  - {time_s: 5.52, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 5.75, deflection: [0.3, 0.0, 0.0]}
  - {time_s: 5.98, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 6.21, deflection: [-0.3, 0.0, 0.0]}
  - {time_s: 6.44, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 6.67, deflection: [0.8, 0.0, 0.0]}
  - {time_s: 6.90, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 7.13, deflection: [-0.8, 0.0, 0.0]}
  - {time_s: 7.36, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 7.59, deflection: [0.0, 0.3, 0.0]}
  - {time_s: 7.82, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 8.05, deflection: [0.0, -0.3, 0.0]}
  - {time_s: 8.28, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 8.51, deflection: [0.0, 0.8, 0.0]}
  - {time_s: 8.74, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 8.97, deflection: [0.0, -0.8, 0.0]}
  - {time_s: 9.20, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 9.43, deflection: [0.0, 0.0, 0.3]}
  - {time_s: 9.66, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 9.89, deflection: [0.0, 0.0, -0.3]}
  - {time_s: 10.12, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 10.35, deflection: [0.0, 0.0, 0.8]}
  - {time_s: 10.58, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 10.81, deflection: [0.0, 0.0, -0.8]}
  - {time_s: 11.04, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 11.27, deflection: [0.3, 0.0, 0.0]}
  - {time_s: 11.50, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 11.73, deflection: [-0.3, 0.0, 0.0]}
  - {time_s: 11.96, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 12.19, deflection: [0.8, 0.0, 0.0]}
  - {time_s: 12.42, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 12.65, deflection: [-0.8, 0.0, 0.0]}
  - {time_s: 12.88, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 13.11, deflection: [0.0, 0.3, 0.0]}
  - {time_s: 13.34, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 13.57, deflection: [0.0, -0.3, 0.0]}
  - {time_s: 13.80, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 14.03, deflection: [0.0, 0.8, 0.0]}
  - {time_s: 14.26, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 14.49, deflection: [0.0, -0.8, 0.0]}
  - {time_s: 14.72, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 14.95, deflection: [0.0, 0.0, 0.3]}
  - {time_s: 15.18, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 15.41, deflection: [0.0, 0.0, -0.3]}
  - {time_s: 15.64, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 15.87, deflection: [0.0, 0.0, 0.8]}
  - {time_s: 16.10, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 16.33, deflection: [0.0, 0.0, -0.8]}
  - {time_s: 16.56, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 16.79, deflection: [0.3, 0.0, 0.0]}
  - {time_s: 17.02, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 17.25, deflection: [-0.3, 0.0, 0.0]}
  - {time_s: 17.48, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 17.71, deflection: [0.8, 0.0, 0.0]}
  - {time_s: 17.94, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 18.17, deflection: [-0.8, 0.0, 0.0]}
  - {time_s: 18.40, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 18.63, deflection: [0.0, 0.3, 0.0]}
  - {time_s: 18.86, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 19.09, deflection: [0.0, -0.3, 0.0]}
  - {time_s: 19.32, deflection: [0.0, 0.0, 0.0]}
  - {time_s: 19.55, deflection: [0.0, 0.8, 0.0]}
  - {time_s: 19.78, deflection: [0.0, 0.0, 0.0]}
