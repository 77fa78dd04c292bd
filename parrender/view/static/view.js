// parrender view: draws the frames the server sends, sends pointer, wheel and key events back.
// Protocol: parrender/view/protocol.py. One frame in flight: each frame is acknowledged once drawn.
"use strict";
(() => {
  const token = new URLSearchParams(location.search).get("token");
  const frame = document.getElementById("frame");
  const overlay = document.getElementById("overlay");
  const ctx = frame.getContext("2d");
  const octx = overlay.getContext("2d");
  const statusEl = document.getElementById("status");
  const infoEl = document.getElementById("info");
  const helpEl = document.getElementById("help");
  const menu = document.getElementById("config");
  const COLORS = { draw: "#4a90e2", readback: "#e2c94a", composite: "#5cc85c" };
  const view = { frames: 0, counts: { jpeg: 0, png: 0 }, last: null, state: {}, keys: [], errors: 0 };
  window.parrenderView = view;  // for tests and curious users
  let seq = 0;
  const sentAt = new Map();  // input seq -> performance.now() when sent
  let lastSeqShown = 0;

  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws` +
                           (token ? `?token=${encodeURIComponent(token)}` : ""));
  ws.binaryType = "arraybuffer";

  function send(msg) { if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(msg)); }
  function input(msg) {
    msg.seq = ++seq;
    sentAt.set(seq, performance.now());
    if (sentAt.size > 1000) sentAt.delete(sentAt.keys().next().value);
    send(msg);
  }
  function setStatus(text, error) {
    statusEl.textContent = text || "";
    statusEl.className = error ? "error" : "";
  }
  function applyState(s) {
    Object.assign(view.state, s);
    helpEl.hidden = !view.state.help;
    overlay.style.display = view.state.overlay ? "block" : "none";
    if (view.state.config) menu.value = view.state.config;
  }

  ws.onmessage = async (ev) => {
    if (typeof ev.data === "string") {
      const msg = JSON.parse(ev.data);
      if (msg.type === "hello") {
        view.keys = msg.keys;
        menu.replaceChildren(...msg.configs.map((name) => new Option(name, name)));
        helpEl.textContent = msg.help_lines.join("\n");
      }
      if (msg.type === "error") view.errors += 1;
      applyState(msg);
      if (msg.text) setStatus(msg.text, msg.type === "error");
      return;
    }
    const data = new DataView(ev.data);
    const length = data.getUint32(0, true);
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(ev.data, 4, length)));
    const blob = new Blob([new Uint8Array(ev.data, 4 + length)], { type: `image/${header.format}` });
    let bitmap;
    try {
      bitmap = await createImageBitmap(blob);
    } catch (err) {
      setStatus(`undecodable frame: ${err}`, true);
      send({ type: "ack", frame: header.frame, latency_ms: null });
      return;
    }
    if (frame.width !== header.width || frame.height !== header.height) {
      frame.width = overlay.width = header.width;
      frame.height = overlay.height = header.height;
    }
    ctx.drawImage(bitmap, 0, 0);
    bitmap.close();
    let latency = null;
    if (header.seq > lastSeqShown && sentAt.has(header.seq)) {
      latency = performance.now() - sentAt.get(header.seq);
      lastSeqShown = header.seq;
    }
    view.frames += 1;
    view.counts[header.format] += 1;
    view.last = header;
    drawOverlay(header);
    infoEl.textContent = `${header.config} · ${header.shading} · ${header.format}` +
      (header.quality ? ` q${header.quality}` : "") + ` · ${header.frame_ms.toFixed(1)} ms · ${header.fps.toFixed(1)} FPS`;
    send({ type: "ack", frame: header.frame, latency_ms: latency });
  };
  ws.onclose = (ev) => setStatus(`disconnected (${ev.code})`, true);

  // eqPly's statistics overlay: one row per worker, draw / readback / composite on a shared time axis
  function drawOverlay(h) {
    octx.clearRect(0, 0, overlay.width, overlay.height);
    if (!view.state.overlay) return;
    const rows = h.workers.length;
    const scale = Math.max(h.frame_ms, ...h.workers.map((w) => w.busy + w.composite), 1);
    const left = 70, width = Math.min(overlay.width - left - 20, 480), rowH = 14, top = overlay.height - 24 - rows * (rowH + 4);
    octx.fillStyle = "rgba(0,0,0,0.6)";
    octx.fillRect(0, top - 26, left + width + 16, rows * (rowH + 4) + 50);
    octx.font = "12px sans-serif";
    octx.fillStyle = "#fff";
    octx.fillText(`${h.fps.toFixed(1)} FPS · frame ${h.frame_ms.toFixed(1)} ms · encode ${h.encode_ms.toFixed(1)} ms`, 8, top - 10);
    h.workers.forEach((w, i) => {
      const y = top + i * (rowH + 4);
      octx.fillStyle = "#ccc";
      octx.fillText(`worker ${i}`, 8, y + 11);
      let x = left;
      for (const [name, ms] of [["draw", w.draw], ["readback", w.readback], ["composite", w.composite]]) {
        const px = (ms / scale) * width;
        octx.fillStyle = COLORS[name];
        octx.fillRect(x, y, Math.max(px, 1), rowH);
        x += px;
      }
    });
    let x = left;
    for (const name of Object.keys(COLORS)) {
      octx.fillStyle = COLORS[name];
      octx.fillRect(x, top + rows * (rowH + 4) + 2, 10, 10);
      octx.fillStyle = "#ccc";
      octx.fillText(name, x + 14, top + rows * (rowH + 4) + 11);
      x += 90;
    }
  }

  function position(ev) {
    const r = frame.getBoundingClientRect();
    return { x: (ev.clientX - r.left) * (frame.width / r.width), y: (ev.clientY - r.top) * (frame.height / r.height) };
  }
  frame.addEventListener("pointerdown", (ev) => {
    frame.setPointerCapture(ev.pointerId);
    frame.focus();
    input({ type: "pointer", action: "down", ...position(ev), buttons: ev.buttons });
    ev.preventDefault();
  });
  frame.addEventListener("pointermove", (ev) => {
    if (ev.buttons) input({ type: "pointer", action: "move", ...position(ev), buttons: ev.buttons });
  });
  frame.addEventListener("pointerup", (ev) => input({ type: "pointer", action: "up", ...position(ev), buttons: ev.buttons }));
  frame.addEventListener("contextmenu", (ev) => ev.preventDefault());
  frame.addEventListener("wheel", (ev) => {
    // deltaMode 1 is lines: about 33 pixels each, 3 lines a notch
    input({ type: "wheel", dy: ev.deltaMode === 1 ? ev.deltaY * 33 : ev.deltaY });
    ev.preventDefault();
  }, { passive: false });
  window.addEventListener("keydown", (ev) => {
    if (ev.target === menu || ev.ctrlKey || ev.altKey || ev.metaKey || !view.keys.includes(ev.key)) return;
    input({ type: "key", key: ev.key });
    ev.preventDefault();
  });
  menu.addEventListener("change", () => { send({ type: "config", name: menu.value }); frame.focus(); });
})();
