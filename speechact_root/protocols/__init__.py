"""Wire formats of the servo buses (``speechact.protocols``): register tables and packet codecs.

One place for what the drivers (``speechact.driver.bus``), the protocol-level mocks
(``speechact.sim``) and the description checks (``speechact.retarget_robot``) all need, so that
each imports it downward and none imports another's layer.
"""
