"""The benchmark commands of ``drhcc bench``, one module per table: core, net, faults, live
(common: what they share)."""
