// Reading and writing NumPy .npy files (the API's binary array format): little-endian float16/32/64 and uint8,
// C order. Just enough for the Explore page; the server checks everything it is sent.
"use strict";

const npy = {
  read(buffer) {
    const bytes = new Uint8Array(buffer);
    const magic = String.fromCharCode(...bytes.slice(1, 6));
    if (bytes[0] !== 0x93 || magic !== "NUMPY") throw new Error("not a .npy file");
    const view = new DataView(buffer);
    const major = bytes[6];
    const headerLength = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
    const start = major === 1 ? 10 : 12;
    const header = new TextDecoder("latin1").decode(bytes.slice(start, start + headerLength));
    const descr = /'descr':\s*'([^']+)'/.exec(header);
    const shape = /'shape':\s*\(([^)]*)\)/.exec(header);
    if (!descr || !shape || /'fortran_order':\s*True/.test(header)) throw new Error("unsupported .npy header");
    const dims = shape[1].split(",").map((s) => s.trim()).filter(Boolean).map(Number);
    const count = dims.reduce((a, b) => a * b, 1);
    const offset = start + headerLength;
    const data = buffer.slice(offset);
    let values;
    switch (descr[1]) {
      case "<f2": values = npy.halfToFloat(new Uint16Array(data, 0, count)); break;
      case "<f4": values = new Float32Array(data, 0, count); break;
      case "<f8": values = Float32Array.from(new Float64Array(data, 0, count)); break;
      case "|u1": values = Float32Array.from(new Uint8Array(data, 0, count), (v) => v / 255); break;
      default: throw new Error(`unsupported dtype ${descr[1]}`);
    }
    return { shape: dims, data: values };
  },

  // A float32 array of ``shape`` as .npy bytes (format 1.0).
  write(shape, data) {
    let header = `{'descr': '<f4', 'fortran_order': False, 'shape': (${shape.join(", ")}${shape.length === 1 ? "," : ""}), }`;
    const total = 10 + header.length + 1;
    header += " ".repeat((64 - (total % 64)) % 64) + "\n";
    const out = new Uint8Array(10 + header.length + data.length * 4);
    out.set([0x93, 78, 85, 77, 80, 89, 1, 0]);
    new DataView(out.buffer).setUint16(8, header.length, true);
    out.set(new TextEncoder().encode(header), 10);
    out.set(new Uint8Array(Float32Array.from(data).buffer), 10 + header.length);
    return out;
  },

  halfToFloat(halves) {
    const out = new Float32Array(halves.length);
    for (let i = 0; i < halves.length; i += 1) {
      const h = halves[i];
      const sign = h & 0x8000 ? -1 : 1;
      const exponent = (h >> 10) & 0x1f;
      const fraction = h & 0x3ff;
      if (exponent === 0) out[i] = sign * 2 ** -14 * (fraction / 1024);
      else if (exponent === 31) out[i] = fraction ? NaN : sign * Infinity;
      else out[i] = sign * 2 ** (exponent - 15) * (1 + fraction / 1024);
    }
    return out;
  },
};
