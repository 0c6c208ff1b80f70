# Learning without an exact model: the ILC identifies the loop from its own trials
# (model_source identified). Its model file is the nominal reference scenario, the prior;
# the plant of `make demo SCENARIO=identified` (sim_plant/config/identified.yaml) is off it
# by tens of percent in five parameters. Three probing trials (well inside the actuator's
# linear range), then the constrained quadratic-cost law on the identified model, refined
# after every trial, the limits bound with a back-off derived from the model's measured
# prediction error. Floats with a decimal point and a mantissa (1.0e-4, not 1e-4).
ilc:
  ros__parameters:
    model_file: ""            # the prior: the reference scenario's loop ("" = built in)
    model_source: identified
    identification:
      prior: nominal          # none: no model beyond T, p and the limits
      probe_trials: 3
      probe_torque: 0.3       # the probes' predicted peak torque change: 30 % of the margin
      backoff_gain: 2.0
    law: quadratic_cost
    constrained: true
    s: 1.0e-6                 # R = s I (Eq. 14), the default (README, Choices)
    deletion: auto            # from the identified model's sampled zeros (Sec. II.D)
    solver: auto
    max_trials: 0
    record_timeout: 0.0
    trajectory:
      kind: optimal_rotation
      smoothing: 1.3e-4
      peak_torque: 0.0
