"""Controllers: pure numpy, no MuJoCo. They see only what a rig's controller sees.

``control.base`` holds the interface (:class:`Measurement`, :class:`Reference`,
:class:`ControlOutput`, :class:`DesignModel`, :class:`Controller`); each block of the method
(CHD, WESN, PPF, bias torque) is a module of its own; :func:`make_controller` looks controllers
up by name.
"""
