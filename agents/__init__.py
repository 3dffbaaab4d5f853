"""Policies, planners and the replanning test bench.

`DigitalTwin` (agents.twin) simulates the current tissue with estimated boundary conditions;
`ReplanningTestBench` (agents.testbench) tests candidate plans on it before the robot moves;
`GraspPlanner` (agents.grasp_planner) chooses where to grasp; `ScriptedRetraction`
(agents.scripted) is the scripted retraction policy (`ScriptedVectorPolicy`: one per sub-env
of a vector env); `camera_prior` (agents.prior) is the scene's prior on the attachments.
Import them from their modules (this
package imports nothing heavy on its own).
"""
