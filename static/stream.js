// The frame side of the play protocol v1 (docs/protocol.md), shared by the play page and the
// staff watch pages: a socket whose binary messages are frames (16-byte little-endian header +
// JPEG), decoded with createImageBitmap, drawn on a canvas in requestAnimationFrame and then
// acknowledged, so the server never has more than two frames in flight to us. Text messages go
// to `onText`.

export function socketUrl(path) {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}${path}`;
}

export class FrameSocket {
  // path: e.g. "/ws/play/apple"; canvas: where frames are drawn; stats: counters the browser
  // tests read (framesDrawn, framesReceived); onText(message), onOpen(), onClose(event).
  constructor({ path, canvas, stats, onText, onOpen, onClose }) {
    this.path = path;
    this.canvas = canvas;
    this.context = canvas.getContext("2d");
    this.stats = stats;
    this.onText = onText || (() => {});
    this.onOpen = onOpen || (() => {});
    this.onClose = onClose || (() => {});
    this.socket = null;
    this.shownSeq = 0; // seq of the newest frame drawn
    this.pending = null;
    this.drawScheduled = false;
  }

  get connected() {
    return this.socket !== null;
  }

  get open() {
    return this.socket !== null && this.socket.readyState === WebSocket.OPEN;
  }

  connect() {
    const socket = new WebSocket(socketUrl(this.path));
    this.socket = socket;
    socket.binaryType = "arraybuffer";
    socket.onopen = () => this.onOpen();
    socket.onmessage = (event) => {
      if (typeof event.data === "string") this.onText(JSON.parse(event.data));
      else this.onFrame(event.data);
    };
    socket.onclose = (event) => {
      if (this.socket === socket) this.socket = null;
      this.onClose(event);
    };
  }

  send(message) {
    if (this.open) this.socket.send(JSON.stringify(message));
  }

  close() {
    if (this.socket) this.socket.close();
  }

  // A new episode starts: its frames count from seq 1 again.
  resetFrames(width, height) {
    this.shownSeq = 0;
    if (width && height) {
      this.canvas.width = width;
      this.canvas.height = height;
    }
  }

  onFrame(data) {
    this.stats.framesReceived += 1;
    const header = new DataView(data, 0, 16);
    const seq = header.getUint32(0, true);
    createImageBitmap(new Blob([data.slice(16)], { type: "image/jpeg" })).then((bitmap) => {
      // Decodes may finish out of order: never draw a frame older than one already drawn.
      if (seq <= this.shownSeq || (this.pending && this.pending.seq > seq)) {
        bitmap.close();
        return;
      }
      if (this.pending) this.pending.bitmap.close();
      this.pending = { bitmap, seq };
      if (!this.drawScheduled) {
        this.drawScheduled = true;
        requestAnimationFrame(() => this.draw());
      }
    });
  }

  draw() {
    this.drawScheduled = false;
    if (!this.pending) return;
    const { bitmap, seq } = this.pending;
    this.pending = null;
    this.context.drawImage(bitmap, 0, 0, this.canvas.width, this.canvas.height);
    bitmap.close();
    this.stats.framesDrawn += 1;
    this.shownSeq = seq;
    this.send({ type: "ack", seq });
  }
}
