# CMA-ES (pycma's default learning rates) with pycma's noise handler: 6 new samples + 1 re-evaluation a bout.
name: cmaes_noise
preset: pycma
popsize: 7
sigma0: 150.0
mean0: [200.0, 200.0]
lower: [0.0, 0.0]
upper: [400.0, 400.0]
c_mean: 1.0
reevaluations: 1
