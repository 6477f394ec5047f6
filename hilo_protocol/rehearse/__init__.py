"""Rehearsals: many virtual participants through a protocol, scored on the true cost.

``hilo-rehearse <data_dir>`` reads every participant folder a (multi)run wrote on the
simulator and reports the relative regret of each optimiser's recommendation after a
number of evaluations, paired tests against the recommended optimiser, and the power
of the validation design (docs/rehearse.md).
"""
