"""Commissioning: identify the axis from an excitation run, tune the gains, check them in frequency.

- excitation: the multisine reference, offline (record) and on the rig (rig_run) runs;
- identify: closed-loop output-error fit of K1/(A s^3 + B s^2 + C s), fit report;
- frequency: ETFE, frequency-domain fit, the laws' loops, margins and Bode plots;
- tune: the gain search with Monte Carlo robustness and the acceptance comparison.
See docs/commissioning.md.
"""
