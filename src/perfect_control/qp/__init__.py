"""The one-step QP of eq. (12): the CasADi d-step prediction model, the parametric QP type shared with the
MPC (vectors affine in the step's data, matrices fixed), the four formulations and ``OneStepQP``.
"""
