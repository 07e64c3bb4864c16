"""Perishable inventory (paper section 6.2.1): the MDP, demand features, the MC-dropout demand
model and its serving forecaster, and the MPC planner."""
