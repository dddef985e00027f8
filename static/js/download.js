// "download CSV" and "download PNG" buttons for a plot, made in the browser from the plotted
// numbers and the drawn canvas (no round trip to the server).

/** Save `blob` as `filename` through a temporary link. */
export function saveBlob(blob, filename) {
  const url = URL.createObjectURL(blob);
  const a = document.createElement('a');
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  // The click has started the download; the URL may go once the event loop moves on.
  setTimeout(() => URL.revokeObjectURL(url), 0);
}

/**
 * A bar with the two buttons. `csv()` returns the CSV text, `canvas()` the canvas to save
 * (both read at click time, so they follow redraws). `name` is the file names' stem.
 */
export function downloadBar({ name, csv, canvas, label = name }) {
  const bar = document.createElement('div');
  bar.className = 'downloads';
  const button = (text, onClick) => {
    const b = document.createElement('button');
    b.setAttribute('aria-label', `${text}: ${label}`);
    b.type = 'button';
    b.className = 'download';
    b.textContent = text;
    b.addEventListener('click', onClick);
    return b;
  };
  bar.append(
    button('download CSV', () => saveBlob(new Blob([csv()], { type: 'text/csv' }), `${name}.csv`)),
    button('download PNG', () => canvas().toBlob((blob) => blob && saveBlob(blob, `${name}.png`), 'image/png')),
  );
  return bar;
}
