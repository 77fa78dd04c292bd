"""``parrender view``: watch and steer the engine live in a browser.

The parts: ``protocol`` (the typed messages the page sends and their validation; the binary frame
header the server sends), ``trackball`` (the camera a pointer steers), ``encode`` (JPEG / PNG
encoders and the measured choice between them), ``host`` (the engine on its own thread, live
config and setting switches in the background), ``session`` (one client: its view, keys, frame
pacing), ``server`` (the aiohttp application: page, WebSocket, token, Origin, limits),
``cdp`` (a minimal Chrome DevTools client for the browser test and ``view --measure``) and
``measure`` (event-to-displayed-frame latency and frame rate). The page is ``static/``.
"""
