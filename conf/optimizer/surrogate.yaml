# Recommended: the paper's CMA-ES walks the same trials; the stiffness validated and
# carried to the next day comes from a Gaussian-process model of every trial with a
# random effect per bout (docs/optimizers.md). Chosen on the rehearsal benchmark.
name: surrogate
preset: paper
popsize: 7
sigma0: 150.0
mean0: [200.0, 200.0]
lower: [0.0, 0.0]
upper: [400.0, 400.0]
c_mean: 1.0
# generations told before the model recommends (before: the CMA-ES mean)
surrogate_after: 3
