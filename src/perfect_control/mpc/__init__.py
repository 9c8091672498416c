"""Multi-horizon MPC: weights and bounds (``settings``), the condensed and sparse QPs (``problem``), the
controller ``MPC`` with its ``MPCPlan`` (``controller``), and its relations to the perfect control law.
"""
