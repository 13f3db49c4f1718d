// Usage: node --experimental-websocket cdp_shot.mjs DEVTOOLS_PORT URL OUT_PREFIX STEPS...
// STEPS: wait:S | size:W,H | click:X,Y | shot:NAME   (run in order)
import { writeFileSync } from "node:fs";
const [port, url, prefix, ...steps] = process.argv.slice(2);
const targets = await (await fetch(`http://127.0.0.1:${port}/json/list`)).json();
const page = targets.find((t) => t.type === "page");
const ws = new WebSocket(page.webSocketDebuggerUrl);
await new Promise((r) => ws.addEventListener("open", r));
let id = 0; const pending = new Map();
ws.addEventListener("message", (ev) => {
  const m = JSON.parse(ev.data);
  if (m.id && pending.has(m.id)) { pending.get(m.id)(m); pending.delete(m.id); }
});
const send = (method, params = {}) => new Promise((r) => { const i = ++id; pending.set(i, r); ws.send(JSON.stringify({ id: i, method, params })); });
const sleep = (s) => new Promise((r) => setTimeout(r, s * 1000));
await send("Emulation.setDeviceMetricsOverride", { width: 1400, height: 900, deviceScaleFactor: 1, mobile: false });
await send("Page.navigate", { url });
for (const step of steps) {
  const [op, arg] = step.split(":");
  if (op === "wait") await sleep(+arg);
  else if (op === "size") {
    const [w, h] = arg.split(",").map(Number);
    await send("Emulation.setDeviceMetricsOverride", { width: w, height: h, deviceScaleFactor: 1, mobile: false });
  } else if (op === "click") {
    const [x, y] = arg.split(",").map(Number);
    for (const type of ["mouseMoved", "mousePressed", "mouseReleased"])
      await send("Input.dispatchMouseEvent", { type, x, y, button: "left", clickCount: 1 });
  } else if (op === "shot") {
    const shot = await send("Page.captureScreenshot", { format: "png" });
    writeFileSync(`${prefix}${arg}.png`, Buffer.from(shot.result.data, "base64"));
    console.error(`wrote ${prefix}${arg}.png`);
  }
}
ws.close();
